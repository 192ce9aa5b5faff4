"""Systems of the planning tests' own (not bundled models).

``linear_two_state``: python-control's flatsys example, ``x1' = -x1 + x2``, ``x2' = -2 x2 + u``,
flat output y = x1 (relative degree 2): z = (x1, x2 - x1), v = y'' = x1 - 3 x2 + u.

``double_integrator``: ``p' = w``, ``w' = u`` with |u| <= 1 (limits on the input), flat output p;
the minimum time from rest to rest over a distance D is the bang-bang time 2 sqrt(D).

``pendulum``: a damped pendulum driven by a torque, ``theta' = omega``,
``omega' = -(g / l) sin(theta) - c omega + tau / (m l^2)``, flat output theta, limits on the
rate and the torque, and a quantity (the torque's power tau * omega) with a limit.

``two_carts``: two carts coupled by a cubic spring, each pushed by its own force (two flat
outputs, the positions, each of relative degree 2).
"""

from __future__ import annotations

import casadi as ca

from flatmpc.system import FlatSystem, Parameter, Quantity, Signal

__all__ = ["build_double_integrator", "build_linear_two_state", "build_pendulum", "build_two_carts"]


def build_linear_two_state() -> FlatSystem:
    """python-control's ``StateSpace([[-1, 1], [0, -2]], [[0], [1]], [[1, 0]], 0)`` with y = x1."""
    x1, x2, u = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u")
    return FlatSystem(
        name="linear_two_state",
        description="python-control's flatsys linear example (test system)",
        states=[Signal(x1, "1", "first state", (-10.0, 10.0)), Signal(x2, "1", "second state", (-10.0, 10.0))],
        inputs=[Signal(u, "1", "input", (-50.0, 50.0))],
        dynamics=[-x1 + x2, -2 * x2 + u],
        flat_output=[x1],
        output_names=["y"],
    )


def build_double_integrator(u_max: float = 1.0) -> FlatSystem:
    """p' = w, w' = u, |u| <= u_max [m/s^2]; flat output p."""
    pos, vel, u = ca.SX.sym("pos"), ca.SX.sym("vel"), ca.SX.sym("u")
    return FlatSystem(
        name="double_integrator",
        description="double integrator with a bounded input (test system)",
        states=[Signal(pos, "m", "position", (-20.0, 20.0)), Signal(vel, "m/s", "velocity", (-20.0, 20.0))],
        inputs=[Signal(u, "m/s^2", "acceleration", (-5.0, 5.0), limits=(-u_max, u_max))],
        dynamics=[vel, u],
        flat_output=[pos],
        output_names=["p"],
    )


def build_pendulum() -> FlatSystem:
    """A damped, torque-driven pendulum; |omega| <= 2 rad/s, |tau| <= 3 N m, power <= 2 W."""
    th, om, tau = ca.SX.sym("theta"), ca.SX.sym("omega"), ca.SX.sym("tau")
    g, l, m, c = (ca.SX.sym(n) for n in ("g", "l", "m", "c"))
    return FlatSystem(
        name="pendulum",
        description="damped torque-driven pendulum with rate, torque and power limits (test system)",
        states=[Signal(th, "rad", "angle", (-4.0, 4.0)),
                Signal(om, "rad/s", "angular rate", (-10.0, 10.0), limits=(-2.0, 2.0))],
        inputs=[Signal(tau, "N m", "torque", (-20.0, 20.0), limits=(-3.0, 3.0))],
        parameters=[Parameter(g, 9.81, "m/s^2", "gravity"), Parameter(l, 0.5, "m", "length"),
                    Parameter(m, 1.0, "kg", "mass"), Parameter(c, 0.2, "1/s", "damping rate")],
        dynamics=[om, -(g / l) * ca.sin(th) - c * om + tau / (m * l**2)],
        flat_output=[th],
        output_names=["angle"],
        quantities=[Quantity("power", tau * om, "W", "mechanical power of the torque", limits=(-2.0, 2.0))],
    )


def build_two_carts() -> FlatSystem:
    """Two carts on a cubic spring, forces F1, F2 (limited to +-2 N); flat outputs the positions."""
    p1, w1, p2, w2 = (ca.SX.sym(n) for n in ("p1", "w1", "p2", "w2"))
    F1, F2 = ca.SX.sym("F1"), ca.SX.sym("F2")
    k = ca.SX.sym("k")
    spring = k * (p2 - p1) + k * (p2 - p1) ** 3
    return FlatSystem(
        name="two_carts",
        description="two carts coupled by a cubic spring, one force each (test system)",
        states=[Signal(p1, "m", "cart 1 position", (-5.0, 5.0)), Signal(w1, "m/s", "cart 1 velocity", (-5.0, 5.0)),
                Signal(p2, "m", "cart 2 position", (-5.0, 5.0)), Signal(w2, "m/s", "cart 2 velocity", (-5.0, 5.0))],
        inputs=[Signal(F1, "N", "force on cart 1", (-20.0, 20.0), limits=(-2.0, 2.0)),
                Signal(F2, "N", "force on cart 2", (-20.0, 20.0), limits=(-2.0, 2.0))],
        parameters=[Parameter(k, 1.0, "N/m", "spring constant")],
        dynamics=[w1, spring + F1, w2, -spring + F2],
        flat_output=[p1, p2],
        output_names=["y1", "y2"],
    )
