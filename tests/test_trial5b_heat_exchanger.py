"""A counter-current heat exchanger of our own, reduced to two lumped outlet temperatures (hot Th, cold Tc
[K]), both flows as inputs [kg/s], a heat-transfer coefficient exponential in the mean temperature.

Flat through (Th, Tc) with relative degrees (1, 1): a linear state map and an affine input map whose
decoupling is diag(cp (Th_in - Th) / Ch, cp (Tc_in - Tc) / Cc). Operated at 350/320 K (Q = 105 kW), stepped
to 340/325 K at 50 s with the flows' lower limits binding (mh >= 0.33, mc >= 0.6 kg/s: the rest values
move from 0.50/0.84 to 0.36/0.62 kg/s). Measured: MPC-DF's closed-loop J equals NMPC-IPOPT's to 1e-5
relative (874.3 both), no limit exceeded, both outlets on their setpoints to 1e-9 K at the end; with
the plant's UA0 20 % low and beta 50 % high and load channels on both outlets (``with_disturbances``)
the EKF makes MPC-DF offset-free (final errors 0.009/0.012 K after 600 s, 1.20/1.17 K without; flows
limited 0.05..1 kg/s there).
"""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from flatmpc.compare import compare
from flatmpc.experiment import Experiment
from flatmpc.flatness import derive_flatness
from flatmpc.model_loader import load_model

MODEL = textwrap.dedent('''
    import casadi as ca
    from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
    from flatmpc.references import Setpoint
    from flatmpc.sensors import Sensor
    from flatmpc.system import Quantity

    def build():
        Th, Tc, mh, mc = (ca.SX.sym(n) for n in ("Th", "Tc", "mh", "mc"))
        Ch, Cc, cp, UA0, beta, Tref, Thin, Tcin = (ca.SX.sym(n) for n in
                                                   ("Ch", "Cc", "cp", "UA0", "beta", "Tref", "Th_in", "Tc_in"))
        Q = UA0 * ca.exp(beta * ((Th + Tc) / 2 - Tref)) * (0.5 * (Thin - Tc) + 0.5 * (Th - Tcin))
        return FlatSystem(
            name="hx_trial5b", description="counter-current heat exchanger, lumped outlets",
            states=[Signal(Th, "K", "hot outlet", (305.0, 395.0)), Signal(Tc, "K", "cold outlet", (295.0, 385.0))],
            inputs=[Signal(mh, "kg/s", "hot flow", (0.0, 2.0), limits=(0.05, 1.0)),
                    Signal(mc, "kg/s", "cold flow", (0.0, 2.0), limits=(0.05, 1.0))],
            parameters=[Parameter(Ch, 2.09e5, "J/K", positive=True), Parameter(Cc, 2.09e5, "J/K", positive=True),
                        Parameter(cp, 4180.0, "J/(kg K)", positive=True), Parameter(UA0, 1500.0, "W/K", positive=True),
                        Parameter(beta, 0.01, "1/K"), Parameter(Tref, 335.0, "K", positive=True),
                        Parameter(Thin, 400.0, "K", positive=True), Parameter(Tcin, 290.0, "K", positive=True)],
            dynamics=[(mh * cp * (Thin - Th) - Q) / Ch, (mc * cp * (Tcin - Tc) + Q) / Cc],
            flat_output=[Th, Tc], output_names=["hot_out", "cold_out"],
            quantities=[Quantity("duty", Q, "W")],
            sensors=[Sensor("Th", 0.05), Sensor("Tc", 0.05)],
        )

    def scenario():
        return Scenario(
            cost=CostWeights(Q={"Th": 4.0, "Tc": 4.0}, R=400.0), Ts=5.0, Np=20, duration=600.0,
            x0={"Th": 350.0, "Tc": 320.0}, dfff_bandwidth=0.02,
            limits={"mh": (0.33, 1.0), "mc": (0.6, 1.0)},
            reference=Setpoint({"hot_out": [(0.0, 350.0), (50.0, 340.0)],
                                "cold_out": [(0.0, 320.0), (50.0, 325.0)]}),
        )
''')

OFFSET_FREE = textwrap.dedent('''
    from flatmpc.system import with_disturbances
    import hx_trial5b as _hx
    from hx_trial5b import scenario  # noqa: F401

    def build():
        return with_disturbances(_hx.build(), states=["Th", "Tc"])
''')


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("hx_trial5b")
    (d / "hx_trial5b.py").write_text(MODEL)
    (d / "hx_offset_free.py").write_text(OFFSET_FREE)
    return d


def test_flat_with_linear_state_map(model_dir):
    maps = derive_flatness(load_model(model_dir / "hx_trial5b.py").system)
    assert maps.relative_degrees == (1, 1)
    assert maps.verification.passed


def test_mpc_df_cost_equals_nmpc_under_binding_flow_limits(model_dir):
    cmp = compare(str(model_dir / "hx_trial5b.py"), ["mpc-df", "nmpc-ipopt"])
    runs = {r.name: r for r in cmp.runs}
    j_df, j_nmpc = runs["mpc-df"].cost, runs["nmpc-ipopt"].cost
    assert abs(j_df - j_nmpc) <= 1e-3 * j_nmpc, (j_df, j_nmpc)
    u = runs["mpc-df"].result.u
    assert u[:, 0].min() >= 0.33 - 1e-9 and u[:, 1].min() >= 0.6 - 1e-9
    assert np.isclose(u[:, 0].min(), 0.33, atol=1e-6)  # the hot flow's lower limit binds
    assert np.allclose(runs["mpc-df"].result.x[-1], [340.0, 325.0], atol=1e-6)


def test_offset_free_with_load_channels_and_ekf(model_dir):
    plant = {"UA0": 1200.0, "beta": 0.015}  # the flows that hold 340/325 K on it: 0.29/0.49 kg/s
    wide = {"mh": (0.05, 1.0), "mc": (0.05, 1.0)}  # the scenario's 0.33/0.6 kg/s could not hold them
    plain = Experiment.from_model(model_dir / "hx_trial5b.py", plant_parameters=plant, estimator="ekf", limits=wide)
    free = Experiment.from_model(model_dir / "hx_offset_free.py", plant_parameters=plant, estimator="ekf", limits=wide)
    err_plain = np.abs(plain.run("mpc-df").x[-1] - [340.0, 325.0])
    err_free = np.abs(free.run("mpc-df").x[-1] - [340.0, 325.0])
    assert err_plain.max() > 0.5  # without the channels the model error leaves an offset
    assert err_free.max() < 0.05, err_free
