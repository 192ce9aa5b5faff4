"""An estimate inconsistent with its own covariance is warned of (simulate, compare): a motor whose plant differs
from its model (resistance 40 % and flux 10 % off) had 6.4 % of its samples within 3 sigma, its measured speed
estimated 2.2 % off, and no warning."""

import contextlib
import io
from pathlib import Path

import pytest

from flatmpc.cli import main
from flatmpc.cli._estimation import inconsistency_warning
from flatmpc.estimation.metrics import EstimationMetrics
from flatmpc.model_loader import load_model

MODEL = '''"""Interior permanent-magnet synchronous motor in dq coordinates (rotor frame).

States: i_d, i_q [A], mechanical speed w [rad/s]; inputs v_d, v_q [V]; disturbance load torque T_L [N m].

    Ld i_d' = v_d - Rs i_d + p w Lq i_q
    Lq i_q' = v_q - Rs i_q - p w (Ld i_d + psi)
    J w'    = 1.5 p (psi i_q + (Ld - Lq) i_d i_q) - B w - T_L

Flat outputs i_d (relative degree 1) and w (relative degree 2). A 1.2 kW servo: 4 pole pairs,
psi = 0.1 Wb (back-EMF 126 V at 3000 rpm), bus 300 V (per-axis limits +-150 V, v_q binds near top speed).
"""

import math

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Quantity, Scenario, Signal
from flatmpc.references import Setpoint
from flatmpc.sensors import Sensor

W_RATED = 3000 * 2 * math.pi / 60  # 314.16 rad/s


def build() -> FlatSystem:
    i_d, i_q, w, v_d, v_q, TL = (ca.SX.sym(n) for n in ("i_d", "i_q", "w", "v_d", "v_q", "T_L"))
    Rs, Ld, Lq, psi, p, J, B = (ca.SX.sym(n) for n in ("Rs", "Ld", "Lq", "psi", "p", "J", "B"))
    torque = 1.5 * p * (psi * i_q + (Ld - Lq) * i_d * i_q)
    return FlatSystem(
        name="pmsm",
        description="IPMSM in dq coordinates, flat outputs i_d and w",
        states=[
            Signal(i_d, "A", "d-axis current", (-15.0, 5.0)),
            Signal(i_q, "A", "q-axis current", (-25.0, 25.0)),
            Signal(w, "rad/s", "mechanical speed", (-50.0, 400.0)),
        ],
        inputs=[
            Signal(v_d, "V", "d-axis voltage", (-150.0, 150.0), limits=(-150.0, 150.0)),
            Signal(v_q, "V", "q-axis voltage", (-150.0, 150.0), limits=(-150.0, 150.0)),
        ],
        disturbances=[Signal(TL, "N m", "load torque", (-2.0, 2.0))],
        parameters=[
            Parameter(Rs, 0.5, "ohm"), Parameter(Ld, 4e-3, "H"), Parameter(Lq, 6e-3, "H"),
            Parameter(psi, 0.1, "Wb"), Parameter(p, 4.0, "1"), Parameter(J, 1e-3, "kg m^2"),
            Parameter(B, 1e-4, "N m s"),
        ],
        dynamics=[
            (v_d - Rs * i_d + p * w * Lq * i_q) / Ld,
            (v_q - Rs * i_q - p * w * (Ld * i_d + psi)) / Lq,
            (torque - B * w - TL) / J,
        ],
        flat_output=[i_d, w],
        output_names=["id_ref", "speed"],
        quantities=[Quantity("torque", torque, "N m"),
                    Quantity("v_mag", ca.sqrt(v_d**2 + v_q**2), "V")],
        sensors=[Sensor("i_d", 1e-3), Sensor("i_q", 1e-3), Sensor("w", 1e-2)],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"i_d": 1.0, "i_q": 0.1, "w": 1.0}, R=[1e-10, 1e-14]),
        Ts=1e-4, Np=20, duration=0.15,
        x0={"i_d": 0.0, "i_q": 0.0, "w": 0.0},
        limits={"v_d": (-150.0, 150.0), "v_q": (-150.0, 150.0), "i_q": (-20.0, 20.0), "i_d": (-12.0, 3.0)},
        reference=Setpoint({"id_ref": 0.0, "speed": W_RATED}),
        description="0 -> 3000 rpm, |v_d|, |v_q| <= 150 V, |i_q| <= 20 A, i_d in [-12, 3] A (soft)",
    )
'''

PLANT_OFF = ("--plant-param", "Rs=0.7", "--plant-param", "psi=0.09")


def _metrics(shares: dict[str, float], nees: float) -> EstimationMetrics:
    return EstimationMetrics(rms=dict.fromkeys(shares, 0.0), peak=dict.fromkeys(shares, 0.0), within_3sigma=shares,
                             within_3sigma_all=min(shares.values()), nees=nees, step_median=0.0, step_p99=0.0,
                             step_max=0.0)


def test_the_rule_reads_the_states_only(tmp_path: Path):
    (tmp_path / "pmsm.py").write_text(MODEL)
    system = load_model(str(tmp_path / "pmsm.py")).system
    bad = inconsistency_warning(_metrics({"i_d": 0.006, "i_q": 0.9, "w": 0.096, "T_L": 0.0}, 5.85e4), system, "ekf")
    assert bad is not None and "i_d on 0.6 %, w on 9.6 % of the samples" in bad and "i_q" not in bad
    assert "NEES/nx = 5.85e+04" in bad and "with_disturbances" in bad
    # a disturbance channel that absorbs the mismatch has no truth to compare with: it is not judged
    ok = _metrics({"i_d": 0.99, "i_q": 0.99, "w": 0.99, "T_L": 0.0}, 1.1)
    assert inconsistency_warning(ok, system, "ekf") is None


@pytest.mark.slow  # two simulate runs under an EKF: about 10 s each
@pytest.mark.parametrize("plant, warned", [((), False), (PLANT_OFF, True)])
def test_simulate_warns_of_a_biased_estimate(tmp_path: Path, plant: tuple[str, ...], warned: bool):
    (tmp_path / "pmsm.py").write_text(MODEL)
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        main(["simulate", "--model", str(tmp_path / "pmsm.py"), "--controller", "mpc-df", "--estimator", "ekf",
              "--duration", "0.02", *plant])
    lines = [ln for ln in err.getvalue().splitlines() if "inconsistent with its own covariance" in ln]
    assert len(lines) == (1 if warned else 0), err.getvalue()
