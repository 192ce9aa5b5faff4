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


def test_the_channels_follow_the_order_given():
    """Offsets, then loads, each in the order given (not the system's): a profile written in that order drives
    the channels it names. A two-zone block of our own, inputs (delta, Q) and states (c, T), asked in reverse."""
    c, T, delta, Q = (ca.SX.sym(n) for n in ("c", "T", "delta", "Q"))
    s = FlatSystem(name="two_zone", states=[Signal(c, "mol/L", range=(0.0, 1.0)), Signal(T, "K", range=(300.0, 400.0))],
                   inputs=[Signal(delta, "1", range=(-1.0, 1.0)), Signal(Q, "W", range=(0.0, 10.0))],
                   dynamics=[-c + delta, -T + Q], flat_output=[c, T])
    w = with_disturbances(s, inputs=["Q", "delta"], states=["T", "c"])
    assert w.disturbance_names == ("Q_offset", "delta_offset", "T_load", "c_load")
    f = ca.Function("f", [w.x, w.u, w.d], [w.f_expr])
    # each channel acts where its name says: Q's offset on T', delta's on c', the loads on their own states
    out = [float(v) for v in ca.vertsplit(f([0.5, 350.0], [0.0, 0.0], [1.0, 0.0, 0.0, 0.0]))]
    assert out == pytest.approx([-0.5, -349.0])
    out = [float(v) for v in ca.vertsplit(f([0.5, 350.0], [0.0, 0.0], [0.0, 0.0, 0.0, 2.0]))]
    assert out == pytest.approx([1.5, -350.0])
