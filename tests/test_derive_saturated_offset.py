"""A state map affine only by value on the box (a saturated tanh friction law) takes its offset there.

The drive train of the tests' own: two inertias on a compliant shaft, tanh Coulomb friction on both,
speeds in [50, 150] rad/s where tanh(w / 0.5 rad/s) is 1 to rounding, flat output the load angle.
dz/dx is then constant on the box by value only; its offset must be the one on the box (at x = 0,
outside it, tanh is 0 and from_flat was off by Tc2 / k in th1 and 0.27 rad/s in w1).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from flatmpc.flatness import derive_flatness
from flatmpc.flatness.verify import _why
from flatmpc.system import FlatSystem, Parameter, Signal


def _drive_train() -> FlatSystem:
    th1, w1, th2, w2, tau = (ca.SX.sym(n) for n in ("th1", "w1", "th2", "w2", "tau"))
    J1, J2, k, Tc1, Tc2, ws, b1, b2, TL = (ca.SX.sym(n) for n in ("J1", "J2", "k", "Tc1", "Tc2", "ws", "b1", "b2",
                                                                   "TL"))
    return FlatSystem(
        name="drive_train_at_speed",
        states=[Signal(th1, "rad", range=(0, 200)), Signal(w1, "rad/s", range=(50, 150)),
                Signal(th2, "rad", range=(0, 200)), Signal(w2, "rad/s", range=(50, 150))],
        inputs=[Signal(tau, "N m", range=(-50, 50))],
        parameters=[Parameter(J1, 0.02, "kg m^2"), Parameter(J2, 0.1, "kg m^2"), Parameter(k, 300.0, "N m/rad"),
                    Parameter(Tc1, 0.5, "N m"), Parameter(Tc2, 1.0, "N m"), Parameter(ws, 0.5, "rad/s"),
                    Parameter(b1, 0.01, "N m s"), Parameter(b2, 0.05, "N m s"), Parameter(TL, 4.0, "N m")],
        dynamics=[w1, (tau - k * (th1 - th2) - Tc1 * ca.tanh(w1 / ws) - b1 * w1) / J1,
                  w2, (k * (th1 - th2) - Tc2 * ca.tanh(w2 / ws) - b2 * w2 - TL) / J2],
        flat_output=[th2],
    )


def test_a_map_affine_by_value_inverts_on_its_box():
    system = _drive_train()
    maps = derive_flatness(system)
    assert maps.verification.passed, maps.verification.reasons
    assert maps.state_map_kind == "linear"  # x = S z + x0, S and x0 those on the box
    S, _ = maps.state_map_matrices()
    p = system.p_default
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = np.array([rng.uniform(0, 200), rng.uniform(50, 150), rng.uniform(0, 200), rng.uniform(50, 150)])
        z = np.asarray(maps.to_flat(x, np.zeros(maps.n_dbar), p)).reshape(-1)
        x_rt = np.asarray(maps.from_flat(z, np.zeros(maps.n_dbar), p)).reshape(-1)
        np.testing.assert_allclose(x_rt, x, rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(S @ z + maps.state_map_offset(), x, rtol=1e-10, atol=1e-9)


def test_a_wrong_inverse_is_not_called_another_branch():
    err = {"x_nan": np.array([False]), "x": np.array([1e-3]), "z": np.array([1e-4]), "u_nan": np.array([False]),
           "v": np.array([0.0])}
    assert "not another branch" in _why(err, 0, 1e-8)[1]
    err["z"] = np.array([1e-12])  # the same flat coordinates: another branch
    assert _why(err, 0, 1e-8)[1].endswith("(another branch)")
