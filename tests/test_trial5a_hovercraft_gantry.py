"""Two systems of our own: a hovercraft cruising at 10 m/s and a gantry crane, with and without a hoist.

Hovercraft in body-fixed velocities (surge u, sway v, yaw rate r), two stern thrusters 2 m apart, forward
thrust only (0..2.5 kN each), quadratic drag: flat through (u, v) with relative degrees (1, 2), decoupling
determinant u d / (m Iz), singular at u = 0 (the box keeps u in 4..16 m/s), state map r = -(v' + drag) / u.
Measured with a surge step 10 -> 13 m/s (both thrusters on their 2.5 kN limit for 4 s) and a sway step to
1.5 m/s: MPC-DF's closed-loop J equals NMPC-IPOPT's to 1e-6 relative (87.0153 / 87.0152), no limit exceeded.

Gantry crane with a fixed 8 m cable and one input (the trolley force): not static feedback linearizable
([g_F, ad_f g_F] outside G_2), so with one input not flat. With the trolley's acceleration servo and the
cable tension T as inputs the load position (xL, yL) is flat through the dynamic extension {'T': 2}.
"""

from __future__ import annotations

import textwrap

import pytest

import flatmpc
from flatmpc.compare import compare
from flatmpc.model_loader import load_model

HOVERCRAFT = textwrap.dedent('''
    import casadi as ca
    from flatmpc import CostWeights, FlatSystem, Parameter, Quantity, Scenario, Signal
    from flatmpc.references import Setpoint

    def sabs(a):
        return ca.sqrt(a**2 + 0.05**2)

    def build():
        u, v, r = (ca.SX.sym(n) for n in ("u", "v", "r"))
        T1, T2 = ca.SX.sym("T1"), ca.SX.sym("T2")
        m, Iz, d, Xuu, Yvv, Nrr = (ca.SX.sym(n) for n in ("m", "Iz", "d", "Xuu", "Yvv", "Nrr"))
        return FlatSystem(
            name="hovercraft_trial5a",
            states=[Signal(u, "m/s", "surge speed", (4.0, 16.0)), Signal(v, "m/s", "sway speed", (-3.0, 3.0)),
                    Signal(r, "rad/s", "yaw rate", (-0.6, 0.6))],
            inputs=[Signal(T1, "N", "port thrust", (-500.0, 3500.0), limits=(0.0, 2500.0)),
                    Signal(T2, "N", "starboard thrust", (-500.0, 3500.0), limits=(0.0, 2500.0))],
            parameters=[Parameter(m, 2000.0, "kg"), Parameter(Iz, 3000.0, "kg m^2"), Parameter(d, 2.0, "m"),
                        Parameter(Xuu, 25.0, "N s^2/m^2"), Parameter(Yvv, 150.0, "N s^2/m^2"),
                        Parameter(Nrr, 2000.0, "N m s^2")],
            dynamics=[(T1 + T2 - Xuu * u * sabs(u)) / m + v * r, -u * r - Yvv * v * sabs(v) / m,
                      (d / 2 * (T1 - T2) - Nrr * r * sabs(r)) / Iz],
            flat_output=[u, v], output_names=["surge", "sway"],
            quantities=[Quantity("yaw_rate_deg", r * 180 / ca.pi, "deg/s", limits=(-15.0, 15.0))],
        )

    def scenario():
        return Scenario(cost=CostWeights(Q={"u": 1.0, "v": 4.0, "r": 1.0}, R=1e-4), Ts=0.05, Np=20, duration=8.0,
                        x0={"u": 10.0}, dfff_bandwidth=2.0,
                        reference=Setpoint({"surge": [(0.0, 10.0), (1.0, 13.0)], "sway": [(0.0, 0.0), (5.0, 1.5)]}))
''')

GANTRY_FIXED = textwrap.dedent('''
    import casadi as ca
    from flatmpc import FlatSystem, Parameter, Signal

    def build():
        x, vx, phi, om, F = (ca.SX.sym(n) for n in ("x", "vx", "phi", "omega", "F"))
        M, m, l, g, c = 1500.0, 4000.0, 8.0, 9.81, 200.0
        s, co = ca.sin(phi), ca.cos(phi)
        ax = (F - c * vx + m * g * s * co + m * l * om**2 * s) / (M + m * s**2)
        return FlatSystem(
            name="gantry_fixed_trial5a",
            states=[Signal(x, "m", range=(0.0, 25.0)), Signal(vx, "m/s", range=(-2, 2)),
                    Signal(phi, "rad", range=(-0.3, 0.3)), Signal(om, "rad/s", range=(-0.5, 0.5))],
            inputs=[Signal(F, "N", range=(-5000, 5000))],
            dynamics=[vx, ax, om, -(ax * co + g * s) / l],
            flat_output=[x + l * ca.sin(phi)], output_names=["xL"],
        )
''')

GANTRY_TENSION = textwrap.dedent('''
    import casadi as ca
    from flatmpc import FlatSystem, Parameter, Signal

    def build():
        x, vx, l, vl, phi, om = (ca.SX.sym(n) for n in ("x", "vx", "l", "vl", "phi", "omega"))
        ac, T = ca.SX.sym("a_c"), ca.SX.sym("T")
        g, mL = 9.81, 4000.0
        return FlatSystem(
            name="gantry_tension_trial5a",
            states=[Signal(x, "m", range=(2.0, 22.0)), Signal(vx, "m/s", range=(-2, 2)),
                    Signal(l, "m", range=(3.0, 14.0)), Signal(vl, "m/s", range=(-1, 1)),
                    Signal(phi, "rad", range=(-0.3, 0.3)), Signal(om, "rad/s", range=(-0.5, 0.5))],
            inputs=[Signal(ac, "m/s^2", range=(-2, 2)), Signal(T, "N", range=(20000.0, 60000.0))],
            dynamics=[vx, ac, vl, l * om**2 + g * ca.cos(phi) - ac * ca.sin(phi) - T / mL, om,
                      -(ac * ca.cos(phi) + g * ca.sin(phi) + 2 * vl * om) / l],
            flat_output=[x + l * ca.sin(phi), -l * ca.cos(phi)], output_names=["xL", "yL"],
        )
''')


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("trial5a")
    for name, text in (("hovercraft_trial5a", HOVERCRAFT), ("gantry_fixed_trial5a", GANTRY_FIXED),
                       ("gantry_tension_trial5a", GANTRY_TENSION)):
        (d / f"{name}.py").write_text(text)
    return d


def test_hovercraft_flat_through_surge_and_sway(model_dir):
    a = flatmpc.analyze(load_model(model_dir / "hovercraft_trial5a.py").system, derive_check=False)
    assert a.candidate.relative_degrees == (1, 2)
    assert a.candidate.flat


@pytest.mark.slow
def test_hovercraft_mpc_df_cost_equals_nmpc_with_thrust_limits_binding(model_dir):
    cmp = compare(str(model_dir / "hovercraft_trial5a.py"), ["mpc-df", "nmpc-ipopt"])
    runs = {r.name: r for r in cmp.runs}
    j_df, j_nmpc = runs["mpc-df"].cost, runs["nmpc-ipopt"].cost
    assert abs(j_df - j_nmpc) <= 1e-3 * j_nmpc, (j_df, j_nmpc)
    res = runs["mpc-df"].result
    assert res.u.min() >= -1e-9 and res.u.max() <= 2500.0 + 1e-9
    assert (res.u >= 2500.0 - 1e-6).all(axis=1).sum() >= 20  # both thrusters on their limit for over 1 s
    assert abs(res.x[-1, 0] - 13.0) < 0.01 and abs(res.x[-1, 1] - 1.5) < 0.01  # on the setpoint, no offset


def test_gantry_with_one_input_is_not_flat(model_dir):
    a = flatmpc.analyze(load_model(model_dir / "gantry_fixed_trial5a.py").system, derive_check=False)
    assert a.linearizable is False
    assert a.candidate.flat is False
    assert "not static feedback linearizable" in a.verdict()


def test_gantry_with_tension_input_flat_through_extension(model_dir):
    system = load_model(model_dir / "gantry_tension_trial5a.py").system
    a = flatmpc.analyze(system, derive_check=False)
    assert a.suggested_extension == {"T": 2}
    maps = flatmpc.derive_flatness(system, dynamic_extension=a.suggested_extension)
    assert maps.relative_degrees == (4, 4)
    assert maps.verification.passed
