"""Own systems for the flatness-analysis tests, in natural physical coordinates.

Linear: a DC motor (3 states, 1 input), two masses on springs driven at the first (4, 1), a cart
with an actuator lag and a heated damper (4 states, 2 inputs, controllability indices (3, 1)),
two carts coupled by a spring, each with its own force (4, 2; indices (2, 2)), an active
suspension written in its deflections (4, 1; the flat output a combination of them) and three
masses with an internal actuator in stroke coordinates (6, 2; indices (4, 2)).
Nonlinear: a kinematic system that is not static feedback linearizable, and a planar
quadrotor (PVTOL without the rolling-moment coupling) that is flat through a dynamic extension.
Each system's own ``flat_output`` is a deliberately poor guess, so the analysis must find the
flat output.
"""

from __future__ import annotations

import casadi as ca

from flatmpc.system import FlatSystem, Parameter, Signal


def dc_motor() -> FlatSystem:
    """Angle, speed and current of a DC motor driven by its voltage: flat output the angle."""
    th, w, i, V = (ca.SX.sym(n) for n in ("th", "w", "i", "V"))
    J, b, k, R, L = 2e-4, 1e-4, 0.05, 1.2, 3e-3  # kg m^2, N m s, N m/A, Ohm, H
    return FlatSystem(
        name="dc_motor",
        states=[Signal(th, "rad", range=(-3.0, 3.0)), Signal(w, "rad/s", range=(-100.0, 100.0)),
                Signal(i, "A", range=(-5.0, 5.0))],
        inputs=[Signal(V, "V", range=(-24.0, 24.0))],
        dynamics=[w, (k * i - b * w) / J, (V - R * i - k * w) / L],
        flat_output=[i],
    )


def two_masses() -> FlatSystem:
    """Two masses on springs (wall - k1 - m1 - k2 - m2), the force on m1: flat output x2."""
    x1, v1, x2, v2, F = (ca.SX.sym(n) for n in ("x1", "v1", "x2", "v2", "F"))
    m1, m2, k1, k2, c = 2.0, 0.5, 400.0, 150.0, 3.0
    return FlatSystem(
        name="two_masses",
        states=[Signal(x1, "m", range=(-0.1, 0.1)), Signal(v1, "m/s"), Signal(x2, "m", range=(-0.1, 0.1)),
                Signal(v2, "m/s")],
        inputs=[Signal(F, "N", range=(-50.0, 50.0))],
        dynamics=[v1, (-k1 * x1 - k2 * (x1 - x2) - c * (v1 - v2) + F) / m1, v2,
                  (k2 * (x1 - x2) + c * (v1 - v2)) / m2],
        flat_output=[x1],
    )


def lagged_cart() -> FlatSystem:
    """A cart pushed through an actuator lag, braked by a damper whose heating a second input drives.

    States p [m], v [m/s], actuator force Fa [N], damper temperature T [K above ambient]; the
    damper's force grows with T. Controllability indices (3, 1).
    """
    p, v, Fa, T, u, q = (ca.SX.sym(n) for n in ("p", "v", "Fa", "T", "u", "q"))
    m, tau, c0, cT, a, bq = 10.0, 0.05, 5.0, 0.2, 0.1, 0.02
    return FlatSystem(
        name="lagged_cart",
        states=[Signal(p, "m"), Signal(v, "m/s"), Signal(Fa, "N", range=(-100.0, 100.0)),
                Signal(T, "K", range=(0.0, 50.0))],
        inputs=[Signal(u, "N", range=(-100.0, 100.0)), Signal(q, "W", range=(0.0, 500.0))],
        dynamics=[v, (Fa - c0 * v - cT * T) / m, (u - Fa) / tau, -a * T + bq * q],
        flat_output=[v, T],
    )


def coupled_carts() -> FlatSystem:
    """Two carts coupled by a spring and a damper, a force on each: indices (2, 2)."""
    x1, v1, x2, v2, F1, F2 = (ca.SX.sym(n) for n in ("x1", "v1", "x2", "v2", "F1", "F2"))
    m1, m2, k, c = 1.0, 3.0, 200.0, 4.0
    return FlatSystem(
        name="coupled_carts",
        states=[Signal(x1, "m"), Signal(v1, "m/s"), Signal(x2, "m"), Signal(v2, "m/s")],
        inputs=[Signal(F1, "N", range=(-20.0, 20.0)), Signal(F2, "N", range=(-20.0, 20.0))],
        dynamics=[v1, (-k * (x1 - x2) - c * (v1 - v2) + F1) / m1, v2, (k * (x1 - x2) + c * (v1 - v2) + F2) / m2],
        flat_output=[v1, v2],
    )


def suspension_deflections() -> FlatSystem:
    """A linear active suspension on a flat road, in its deflections.

    States: suspension deflection s = zs - zu [m], tire deflection t = zu [m], and the chassis
    and wheel velocities vs, vu [m/s]; the actuator force F acts between the masses. The flat
    output is the momentum-weighted position ms*zs + mu*zu = ms*s + (ms + mu)*t, a combination
    in these coordinates.
    """
    s, t, vs, vu, F = (ca.SX.sym(n) for n in ("s", "t", "vs", "vu", "F"))
    ms, mu, ks, cs, kt = 300.0, 40.0, 20000.0, 1500.0, 180000.0
    fs = ks * s + cs * (vs - vu)
    return FlatSystem(
        name="suspension_deflections",
        states=[Signal(s, "m", range=(-0.1, 0.1)), Signal(t, "m", range=(-0.02, 0.02)),
                Signal(vs, "m/s"), Signal(vu, "m/s", range=(-2.0, 2.0))],
        inputs=[Signal(F, "N", range=(-3000.0, 3000.0))],
        dynamics=[vs - vu, vu, (-fs + F) / ms, (fs - kt * t - F) / mu],
        flat_output=[s],
    )


def stroke_chain() -> FlatSystem:
    """Three masses: an internal actuator Fa between m1 and m2, whose stroke s = x2 - x1 is a state,
    a spring between m2 and m3, and a force Fb on m3: indices (4, 2), flat output
    (x1 + m2/(m1 + m2) s, x3), the first pair's centre of mass and the third mass."""
    x1, v1, s, ds, x3, v3, Fa, Fb = (ca.SX.sym(n) for n in ("x1", "v1", "s", "ds", "x3", "v3", "Fa", "Fb"))
    m1, m2, m3, k0, c1, k2, c3 = 3.0, 1.0, 2.0, 5000.0, 15.0, 2000.0, 30.0
    f2 = k2 * (x1 + s - x3)
    a1 = (-k0 * x1 + c1 * ds - Fa) / m1
    a2 = (-f2 - c1 * ds + Fa) / m2
    return FlatSystem(
        name="stroke_chain",
        states=[Signal(x1, "m", range=(-0.05, 0.05)), Signal(v1, "m/s"), Signal(s, "m", range=(-0.05, 0.05)),
                Signal(ds, "m/s"), Signal(x3, "m", range=(-0.05, 0.05)), Signal(v3, "m/s")],
        inputs=[Signal(Fa, "N", range=(-300.0, 300.0)), Signal(Fb, "N", range=(-300.0, 300.0))],
        dynamics=[v1, a1, ds, a2 - a1, v3, (f2 - c3 * v3 + Fb) / m3],
        flat_output=[x1, x3],
    )


LINEAR = {
    "dc_motor": (dc_motor, (3,)),
    "two_masses": (two_masses, (4,)),
    "lagged_cart": (lagged_cart, (3, 1)),
    "coupled_carts": (coupled_carts, (2, 2)),
    "suspension_deflections": (suspension_deflections, (4,)),
    "stroke_chain": (stroke_chain, (4, 2)),
}
"""name -> (builder, controllability indices)."""


def unicycle_like() -> FlatSystem:
    """x1' = u1, x2' = u2, x3' = x2 u1 (a kinematic chain): not static feedback linearizable.

    Flat through (x1, x3) with u1 prolonged once (away from u1 = 0).
    """
    x1, x2, x3, u1, u2 = (ca.SX.sym(n) for n in ("x1", "x2", "x3", "u1", "u2"))
    return FlatSystem(
        name="chained",
        states=[Signal(x1, "m"), Signal(x2, "1"), Signal(x3, "m")],
        inputs=[Signal(u1, "m/s", range=(0.5, 1.5)), Signal(u2, "1/s")],
        dynamics=[u1, u2, x2 * u1],
        flat_output=[x1, x3],
    )


def planar_quadrotor(thrust_range: tuple[float, float] = (6.0, 14.0)) -> FlatSystem:
    """A planar quadrotor: position (x, y), attitude th; thrust per unit mass T and angular acceleration a.

    x'' = -T sin(th), y'' = T cos(th) - g, th'' = a: a PVTOL without the rolling-moment coupling.
    With the output (x, y) the decoupling matrix is singular everywhere (a does not appear); T
    prolonged twice gives relative degrees (4, 4) and 8 states.
    """
    x, vx, y, vy, th, w = (ca.SX.sym(n) for n in ("x", "vx", "y", "vy", "th", "w"))
    T, a, g = ca.SX.sym("T"), ca.SX.sym("a"), ca.SX.sym("g")
    return FlatSystem(
        name="planar_quadrotor",
        states=[Signal(x, "m"), Signal(vx, "m/s"), Signal(y, "m"), Signal(vy, "m/s"),
                Signal(th, "rad", range=(-0.5, 0.5)), Signal(w, "rad/s")],
        inputs=[Signal(T, "m/s^2", "thrust per unit mass", thrust_range), Signal(a, "rad/s^2", "angular acceleration")],
        parameters=[Parameter(g, 9.81, "m/s^2", "gravity")],
        dynamics=[vx, -T * ca.sin(th), vy, T * ca.cos(th) - g, w, a],
        flat_output=[x, y],
        output_names=["px", "py"],
    )
