"""``flatmpc plan`` warns when the planned motion passes through the decoupling matrix's singular set.

A propeller carriage (thrust kT n|n|) planned over 8 s reverses its propeller at n = 0 mid-motion, where
the torque the input map asks for is unbounded; the 201 samples of the report stepped over the spike
and the command said the plan stayed inside every limit.
"""

from pathlib import Path

import pytest

from flatmpc.cli import main

_MODEL = '''
import casadi as ca
from flatmpc import FlatSystem, Parameter, Signal

def build():
    x, v, n, tau = (ca.SX.sym(s) for s in ("x", "v", "n", "tau"))
    m, kT, c, J, kQ = (ca.SX.sym(s) for s in ("m", "kT", "c", "J", "kQ"))
    return FlatSystem(
        name="prop_cart",
        states=[Signal(x, "m", "position", (-5.0, 15.0)), Signal(v, "m/s", "speed", (-3.0, 3.0)),
                Signal(n, "rev/s", "propeller speed", (-60.0, 60.0))],
        inputs=[Signal(tau, "N m", "motor torque", (-5.0, 5.0), limits=(-2.0, 2.0))],
        parameters=[Parameter(m, 50.0, "kg"), Parameter(kT, 0.05, "N s^2"), Parameter(c, 2.0, "N s/m"),
                    Parameter(J, 0.01, "kg m^2"), Parameter(kQ, 0.002, "N m s^2")],
        dynamics=[v, (kT * n * ca.fabs(n) - c * v) / m, (tau - kQ * n * ca.fabs(n)) / J],
        flat_output=[x],
        output_names=["pos"],
    )
'''


def test_reversal_through_the_singular_set_is_named(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    model = tmp_path / "prop_cart.py"
    model.write_text(_MODEL)
    rc = main(["plan", str(model), "--from", "pos=0", "--to", "pos=5", "--T", "8"])
    err = capfd.readouterr().err
    assert rc == 0
    assert "passes through the singular set of the decoupling matrix at t = " in err, err
    worst = float(err.split("tau reaches ")[1].split()[0])
    assert abs(worst) > 2.0  # beyond the torque limit the sampled report never saw


def test_regular_plan_has_no_warning(capfd: pytest.CaptureFixture[str]) -> None:
    assert main(["plan", "two_tank", "--from", "h2=10", "--to", "h2=15", "--T", "120"]) == 0
    assert "singular set" not in capfd.readouterr().err


def test_min_time_says_it_searches_before_it_starts(monkeypatch: pytest.MonkeyPatch,
                                                     capfd: pytest.CaptureFixture[str]) -> None:
    # the search itself takes 5-60 s (covered by the slow planning tests); here only what is said before it
    import flatmpc.references
    from flatmpc.errors import ConfigurationError

    def refuse(*args: object, **kwargs: object) -> None:
        print("search started")
        raise ConfigurationError("no plan")

    monkeypatch.setattr(flatmpc.references, "plan_minimum_time", refuse)
    assert main(["plan", "two_tank", "--from", "h2=10", "--to", "h2=15", "--min-time"]) == 2
    cap = capfd.readouterr()
    assert "note: --min-time searches T by bisection" in cap.err and "search started" in cap.out
