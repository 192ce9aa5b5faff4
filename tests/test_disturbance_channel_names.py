"""with_disturbances names its channels <input>_offset and <state>_load; a model that already uses such
a name (an output called T_load beside a load on T) gets one error naming the channel and the clash."""

from __future__ import annotations

import casadi as ca
import pytest

from flatmpc.errors import NameClashError
from flatmpc.system import FlatSystem, Parameter, Quantity, Signal, with_disturbances


def _heater(output_name: str, quantity_name: str) -> FlatSystem:
    """An electrically heated block: C T' = P - h (T - Ta), output the block temperature."""
    T, P = ca.SX.sym("T"), ca.SX.sym("P")
    C, h, Ta = ca.SX.sym("C"), ca.SX.sym("h"), ca.SX.sym("Ta")
    return FlatSystem(
        name="heater",
        states=[Signal(T, "K", "block temperature", (300.0, 600.0))],
        inputs=[Signal(P, "W", "heater power", (0.0, 2000.0))],
        parameters=[Parameter(C, 500.0, "J/K"), Parameter(h, 2.0, "W/K"), Parameter(Ta, 300.0, "K")],
        dynamics=[(P - h * (T - Ta)) / C],
        flat_output=[T],
        output_names=[output_name],
        quantities=[Quantity(quantity_name, h * (T - Ta), "W")],
    )


@pytest.mark.parametrize(
    ("output", "quantity", "kwargs", "channel", "kind"),
    [
        ("T_load", "loss", {"states": ["T"]}, "T_load", "flat output"),
        ("temp", "P_offset", {"inputs": ["P"]}, "P_offset", "quantity"),
    ],
)
def test_a_channel_name_already_in_the_model_is_named_in_the_error(output, quantity, kwargs, channel, kind) -> None:
    with pytest.raises(NameClashError) as err:
        with_disturbances(_heater(output, quantity), **kwargs)
    msg = str(err.value)
    assert msg.startswith("with_disturbances:")  # said where the name came from, not as a clash in the model
    assert f"'{channel}'" in msg and f"a {kind} of 'heater'" in msg and "rename" in msg


def test_free_names_add_the_channels() -> None:
    aug = with_disturbances(_heater("temp", "loss"), inputs=["P"], states=["T"])
    assert aug.disturbance_names == ("P_offset", "T_load")
