"""Nonlinear quarter-car active suspension (Rodriguez-Guevara et al., Mathematics 2023, 11(4), 1067).

Paper eqs. 1-4 with Table 1 values; flat output L = ms*zs + mu*zu (eq. 5). The road height zr is
the disturbance; its derivatives enter the flatness maps.

    ms*zs'' + fcs + fks = FA
    mu*zu'' + kt*(zu - zr) - fks - fcs = -FA
    fks = ks*(zs - zu) + kns*(zs - zu)^3
    fcs = cs*(zs' - zu') + cns*(zs' - zu')^2 * sgn(zs' - zu')
"""

from __future__ import annotations

import casadi as ca

from flatmpc.roads.bump import Bump
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.sensors import Sensor
from flatmpc.system import FlatSystem, Parameter, Quantity, Signal

SENSORS = (
    # a suspension-travel potentiometer / LVDT: 1e-5 m/sqrt(Hz) (0.14 mm std at 200 Hz)
    Sensor("suspension_deflection", 1e-5, description="suspension travel sensor"),
    # MEMS accelerometers, about 200 ug/sqrt(Hz) on the chassis, 500 ug/sqrt(Hz) (a wider range) on the wheel
    Sensor("chassis_acceleration", 2e-3, description="accelerometer on the chassis"),
    Sensor("wheel_acceleration", 5e-3, description="accelerometer on the wheel carrier"),
)
"""What an active suspension measures (the road and the absolute heights are not): sampled at the control
rate; the estimators of flatmpc.estimation read them."""


def build() -> FlatSystem:
    """The quarter car with Table 1 parameters and the flat output L = ms*zs + mu*zu."""
    zs, vs, zu, vu = (ca.SX.sym(n) for n in ("zs", "vs", "zu", "vu"))
    FA, zr = ca.SX.sym("FA"), ca.SX.sym("zr")
    ms, mu, ks, cs, kns, cns, kt = (ca.SX.sym(n) for n in ("ms", "mu", "ks", "cs", "kns", "cns", "kt"))

    dz, dv = zs - zu, vs - vu
    fks = ks * dz + kns * dz**3                       # spring force [N]
    fcs = cs * dv + cns * dv**2 * ca.sign(dv)         # damper force [N]
    acc_s = (-fks - fcs + FA) / ms                    # chassis acceleration [m/s^2]
    acc_u = (-kt * zu + fks + fcs - FA + kt * zr) / mu  # wheel acceleration [m/s^2]

    return FlatSystem(
        name="quarter_car",
        description="nonlinear quarter-car active suspension (Rodriguez-Guevara et al. 2023)",
        states=[
            Signal(zs, "m", "chassis displacement", (-0.15, 0.15)),
            Signal(vs, "m/s", "chassis velocity", (-1.0, 1.0)),
            Signal(zu, "m", "wheel displacement", (-0.15, 0.15)),
            Signal(vu, "m/s", "wheel velocity", (-2.0, 2.0)),
        ],
        inputs=[Signal(FA, "N", "actuator force", (-3000.0, 3000.0))],
        disturbances=[Signal(zr, "m", "road height", (-0.12, 0.12))],
        parameters=[
            Parameter(ms, 216.75, "kg", "sprung (chassis) mass", positive=True),
            Parameter(mu, 28.85, "kg", "unsprung (wheel) mass", positive=True),
            Parameter(ks, 21700.0, "N/m", "linear suspension stiffness", positive=True),
            Parameter(cs, 1200.0, "N s/m", "linear suspension damping", range=(0.0, float("inf"))),
            Parameter(kns, 2170.0, "N/m^3", "cubic suspension stiffness", range=(0.0, float("inf"))),
            Parameter(cns, 120.0, "N s^2/m^2", "quadratic suspension damping", range=(0.0, float("inf"))),
            Parameter(kt, 184000.0, "N/m", "tire stiffness", positive=True),
        ],
        dynamics=[vs, acc_s, vu, acc_u],
        flat_output=[ms * zs + mu * zu],
        output_names=["L"],
        quantities=[
            Quantity("chassis_displacement", zs, "m", "chassis displacement zs"),
            Quantity("suspension_deflection", zs - zu, "m", "suspension deflection zs - zu"),
            Quantity("chassis_acceleration", acc_s, "m/s^2", "chassis acceleration zs''"),
            Quantity("tire_deflection", zu - zr, "m", "tire deflection zu - zr"),
            Quantity("wheel_acceleration", acc_u, "m/s^2", "unsprung (wheel) acceleration zu''"),
            Quantity("actuator_force", FA, "N", "actuator force FA"),
            Quantity("actuator_power", FA * dv, "W", "mechanical power delivered by the actuator FA*(zs' - zu')"),
        ],
        sensors=SENSORS,
    )


def scenario() -> Scenario:
    """The paper's experiment (Section 5): Ts = 5 ms, Np = 5, -3000 <= v <= 3000, 14 s, paper road.

    Choices the paper leaves open, each measured in the reproduction report:

    * Q and R are not given. The weights here are Bryson-style: each physical state normalised
      by an acceptable magnitude (chassis and wheel displacement 5 mm, velocities 0.05 m/s and
      0.5 m/s) and v by its bound.
    * Initial state: the paper's road moves at zr'(0) = 0.06 m/s at t = 0, so a wheel at rest
      starts with L_d3 = kt*zr'(0) ~ 1.1e4 kg m/s^3, which |v| <= 3000 needs ~3.7 s to remove.
      We start on the flat origin of the road (the wheel already rolling with it):
      ``initial_state="flat_origin"``.
    * Input hold: eq. 15 evaluated continuously with v held (``"inner_loop"``), as a continuous
      Simulink block computes it; with u held over 5 ms eq. 15 cancels the road only at the
      samples and MPC-DF does far worse, whichever input its prediction holds (the report, 3.).
    """
    return Scenario(
        cost=CostWeights(
            Q={"zs": 1.0 / 0.005**2, "vs": 1.0 / 0.05**2, "zu": 1.0 / 0.005**2, "vu": 1.0 / 0.5**2},
            R=1.0 / 3000.0**2,
        ),
        v_bounds=(-3000.0, 3000.0),
        Ts=0.005,
        duration=14.0,
        Np=5,
        road="paper",
        dfff_bandwidth=30.0,
        controller_options={
            "skyhook": {"c_sky": 2500.0},
            # Comfort-oriented LQR: chassis acceleration weighted at 1/(1 m/s^2)^2 on top of Q.
            "lqr": {"quantity_weights": {"chassis_acceleration": 1.0}},
            # With the road in the prediction, state weights on the absolute zs, zu fight the road
            # (the wheel must follow it), and that MPC diverges. Instead weight the classic
            # suspension quantities, all linear in the flat coordinates, Bryson-style: comfort
            # (1 m/s^2 chassis acceleration), road holding (1 mm tire deflection) and travel (10 cm).
            "mpc-df-preview": {
                "Q": {},
                "quantities": {
                    "chassis_acceleration": 1.0,
                    "tire_deflection": 1.0 / 0.001**2,
                    "suspension_deflection": 1.0 / 0.1**2,
                },
            },
        },
        initial_state="flat_origin",
        input_hold="inner_loop",
        description="paper Section 5; Q, R, the DF-FF poles and the initial state are ours (the paper gives none)",
    )


COMMAND_SCENARIOS = {"compare": "highway_bump", "bench": "highway_bump"}
"""``flatmpc compare`` and ``flatmpc bench`` run the engineering scenario; ``reproduce`` keeps the paper's."""


def scenarios() -> dict[str, Scenario]:
    """Named scenarios besides the paper's (``--scenario NAME``).

    ``highway_bump``: an engineering case where the limits bind and the controllers differ. A
    10 cm (1 - cos) bump, 3 m long, at 25 m/s (90 km/h); the actuator limited to +-1.5 kN (hard)
    and the suspension travel to +-8 cm (soft, exact penalty); the cost on comfort (chassis
    acceleration, 1 m/s^2), road holding (tire deflection, 5 mm) and travel (4 cm), Bryson-style,
    with a negligible weight on v; the travel limit's penalty exact (l1 = 1e6 per unit of its
    width). Np = 20 (100 ms of preview), u held over Ts (zero-order hold), the wheel rolling with
    the road at t = 0. MPC-DF predicts with the previewed road, as NMPC
    does, and solves its QP with DAQP.
    """
    return {
        "highway_bump": Scenario(
            cost=CostWeights(
                Q={},
                R=1.0 / 1e6**2,
                quantities={
                    "chassis_acceleration": 1.0,
                    "tire_deflection": 1.0 / 0.005**2,
                    "suspension_deflection": 1.0 / 0.04**2,
                },
            ),
            Ts=0.005,
            duration=1.0,
            Np=20,
            road=Bump(height=0.10, length=3.0, speed=25.0, start=0.2),
            dfff_bandwidth=30.0,
            controller_options={
                "skyhook": {"c_sky": 2500.0},
                "mpc-df": {"disturbance_model": "preview", "solver": "daqp"},
                "mpc-df-preview": {"solver": "daqp"},
            },
            initial_state="flat_origin",
            input_hold="zoh",
            limits={"FA": (-1500.0, 1500.0), "suspension_deflection": (-0.08, 0.08)},
            # an exact penalty: with l1 = 1e6 a horizon on which the travel limit can be held holds it (NMPC's
            # excess 2e-7 m at Np = 20); with the default 1e4 both MPC-DF and NMPC chose ~0.2 mm beyond it
            soft_penalty=(1e6, 1e6),
            description="10 cm bump at 90 km/h, actuator +-1.5 kN, travel +-8 cm; cost on comfort, road holding "
            "and travel",
        )
    }
