"""Nonlinear half car: body heave and pitch, front and rear wheels, an actuator in each suspension.

States in physical coordinates: body heave zc and pitch theta at the centre of mass (theta > 0
lowers the front), their rates vc and omega, wheel heights zuf, zur and their rates vuf, vur, all
measured from the static equilibrium (gravity balanced by the springs' preload). Inputs: actuator
forces Ff, Fr between body and wheel (> 0 pushes them apart). Disturbances: road heights zrf, zrr
under the two wheels; a road profile gives both, the rear the front delayed by (a + b) / speed
(:class:`flatmpc.roads.AxleRoad`), so the front wheel previews the rear.

Small-angle kinematics: the body's corners above the axles are at ``zsf = zc - a*theta`` and
``zsr = zc + b*theta`` (a, b the distances of the front and rear axle from the centre of mass), so
the body's equations are linear in the corner forces. (With the exact corners ``zc -+ a sin(theta)``
and the pitch moment ``cos(theta) (-a Fbf + b Fbr)`` the half car is not static feedback
linearizable: ``flatmpc.analyze`` finds ``[g_Ff, ad_f g_Ff]`` outside ``G_2``; of the position
outputs only the total vertical momentum keeps relative degree 4, its pitch analogue
``J ln(sec(theta) + tan(theta)) - a muf zuf + b mur zur`` has relative degree 3 wherever
``theta * theta' != 0``. The small-angle form is the one with two flat outputs.)::

    m  zc''    = Fbf + Fbr                     Fbf = Ff - fkf - fcf,  Fbr = Fr - fkr - fcr
    J  theta'' = -a Fbf + b Fbr
    muf zuf''  = -Fbf - ktf (zuf - zrf)
    mur zur''  = -Fbr - ktr (zur - zrr)
    fk = ks D + kn D^3,  fc = cs D' + cn D'^2 sgn(D'),   D = zs - zu (deflection, each axle)

Flat outputs, per axle (relative degree 4 each, derived in ``build``'s docstring)::

    y_f = m_sf * (zc - lf * theta) + muf * zuf,     m_sf = m b / (a + b),  lf = J / (m b)
    y_r = m_sr * (zc + lr * theta) + mur * zur,     m_sr = m a / (a + b),  lr = J / (m a)

the momentum-weighted position of each wheel and of its axle's share of the body, the body taken
at the point a distance J/(m b) ahead of the centre of mass (J/(m a) behind it for the rear): the
rear axle's centre of percussion, the body point a force at the rear axle does not accelerate. For
a body of dynamic index J / (m a b) = 1 that point is the front corner itself and y_f = m_sf zsf +
muf zuf; for a general inertia the corner combination has relative degree 2 (the rear force
accelerates the front corner). Then ``y_f'' = -ktf (zuf - zrf)``, as the quarter car's L, and
``y_f'''' = v_f`` gives Ff.

Parameters are ours, typical of a passenger car's one side; its dynamic index is 0.91, so the rear
axle's centre of percussion lies 1.18 m ahead of the centre of mass, 0.12 m behind the front axle.
"""

from __future__ import annotations

import casadi as ca

from flatmpc.roads.axles import AxleRoad
from flatmpc.roads.bump import Bump
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.system import FlatSystem, Parameter, Quantity, Signal

WHEELBASE = 2.8
"""a + b with the default parameters [m]; the scenario's road delays the rear by WHEELBASE / speed."""


def build() -> FlatSystem:
    """The half car with the per-axle flat outputs y_f, y_r.

    Why these outputs: the actuators' forces enter the body and the wheels through the corner
    forces Fbf, Fbr only. A position output ``y = w . (zc, theta, zuf, zur)`` has ``y''`` free of
    both inputs when w is orthogonal to both forces' accelerations, ``(1/m, -a/J, -1/muf, 0)`` and
    ``(1/m, b/J, 0, -1/mur)``. Those w span a plane: the vehicle's vertical momentum
    ``(m, 0, muf, mur)`` and pitch momentum ``(0, J, -a muf, b mur)``. Its element without zur is
    y_f (the one without zuf, y_r); their sum is the total vertical momentum. For y_f,
    ``m_sf (zc'' - lf theta'') = Fbf`` exactly (Fbr's share cancels at lf = J/(m b)) and
    ``muf zuf'' = -Fbf - ktf (zuf - zrf)``, so ``y_f'' = -ktf (zuf - zrf)``, ``y_f''' = -ktf (vuf -
    zrf')`` and ``y_f'''' = -ktf (zuf'' - zrf'')`` holds Ff with coefficient ktf / muf: relative
    degree 4, decoupling matrix diag(ktf/muf, ktr/mur), the state map linear. The input terms (and
    the springs' and dampers') cancel between the body and the wheel only by value of the
    parameters, not symbol by symbol.
    """
    zc, theta, vc, omega = (ca.SX.sym(n) for n in ("zc", "theta", "vc", "omega"))
    zuf, zur, vuf, vur = (ca.SX.sym(n) for n in ("zuf", "zur", "vuf", "vur"))
    Ff, Fr = ca.SX.sym("Ff"), ca.SX.sym("Fr")
    zrf, zrr = ca.SX.sym("zrf"), ca.SX.sym("zrr")
    names = ("m", "J", "a", "b", "muf", "mur", "ksf", "ksr", "knf", "knr", "csf", "csr", "cnf", "cnr", "ktf", "ktr")
    m, J, a, b, muf, mur, ksf, ksr, knf, knr, csf, csr, cnf, cnr, ktf, ktr = (ca.SX.sym(n) for n in names)

    zsf, zsr = zc - a * theta, zc + b * theta            # body corners above the axles [m]
    vsf, vsr = vc - a * omega, vc + b * omega            # their velocities [m/s]
    Df, Dr, dDf, dDr = zsf - zuf, zsr - zur, vsf - vuf, vsr - vur
    fkf = ksf * Df + knf * Df**3                         # spring forces [N]
    fkr = ksr * Dr + knr * Dr**3
    fcf = csf * dDf + cnf * dDf**2 * ca.sign(dDf)        # damper forces [N]
    fcr = csr * dDr + cnr * dDr**2 * ca.sign(dDr)
    Fbf, Fbr = Ff - fkf - fcf, Fr - fkr - fcr            # upward forces on the body's corners [N]
    acc_c = (Fbf + Fbr) / m                              # heave acceleration [m/s^2]
    acc_th = (-a * Fbf + b * Fbr) / J                    # pitch acceleration [rad/s^2]
    acc_uf = (-Fbf - ktf * (zuf - zrf)) / muf            # wheel accelerations [m/s^2]
    acc_ur = (-Fbr - ktr * (zur - zrr)) / mur

    m_sf, m_sr = m * b / (a + b), m * a / (a + b)        # the body's mass seen at each axle [kg]
    lf, lr = J / (m * b), J / (m * a)                    # centres of percussion of the other axle [m]

    return FlatSystem(
        name="half_car",
        description="nonlinear half car (heave, pitch, two wheels, two actuators), flat outputs per axle",
        states=[
            Signal(zc, "m", "body heave at the centre of mass", (-0.15, 0.15)),
            Signal(theta, "rad", "body pitch (> 0 lowers the front)", (-0.1, 0.1)),
            Signal(vc, "m/s", "body heave velocity", (-1.0, 1.0)),
            Signal(omega, "rad/s", "body pitch rate", (-1.0, 1.0)),
            Signal(zuf, "m", "front wheel height", (-0.15, 0.15)),
            Signal(zur, "m", "rear wheel height", (-0.15, 0.15)),
            Signal(vuf, "m/s", "front wheel velocity", (-2.0, 2.0)),
            Signal(vur, "m/s", "rear wheel velocity", (-2.0, 2.0)),
        ],
        inputs=[
            Signal(Ff, "N", "front actuator force", (-3000.0, 3000.0)),
            Signal(Fr, "N", "rear actuator force", (-3000.0, 3000.0)),
        ],
        disturbances=[
            Signal(zrf, "m", "road height under the front wheel", (-0.12, 0.12)),
            Signal(zrr, "m", "road height under the rear wheel", (-0.12, 0.12)),
        ],
        parameters=[
            Parameter(m, 690.0, "kg", "body (sprung) mass"),
            Parameter(J, 1222.0, "kg m^2", "body pitch inertia about the centre of mass"),
            Parameter(a, 1.3, "m", "front axle to centre of mass"),
            Parameter(b, 1.5, "m", "rear axle to centre of mass"),
            Parameter(muf, 40.0, "kg", "front unsprung (wheel) mass"),
            Parameter(mur, 45.0, "kg", "rear unsprung (wheel) mass"),
            Parameter(ksf, 18000.0, "N/m", "front linear suspension stiffness"),
            Parameter(ksr, 22000.0, "N/m", "rear linear suspension stiffness"),
            Parameter(knf, 1.0e6, "N/m^3", "front cubic suspension stiffness"),
            Parameter(knr, 1.2e6, "N/m^3", "rear cubic suspension stiffness"),
            Parameter(csf, 1000.0, "N s/m", "front linear suspension damping"),
            Parameter(csr, 1000.0, "N s/m", "rear linear suspension damping"),
            Parameter(cnf, 200.0, "N s^2/m^2", "front quadratic suspension damping"),
            Parameter(cnr, 200.0, "N s^2/m^2", "rear quadratic suspension damping"),
            Parameter(ktf, 200000.0, "N/m", "front tire stiffness"),
            Parameter(ktr, 200000.0, "N/m", "rear tire stiffness"),
        ],
        dynamics=[vc, omega, acc_c, acc_th, vuf, vur, acc_uf, acc_ur],
        flat_output=[m_sf * (zc - lf * theta) + muf * zuf, m_sr * (zc + lr * theta) + mur * zur],
        output_names=["y_f", "y_r"],
        quantities=[
            Quantity("chassis_acceleration", acc_c, "m/s^2", "body heave acceleration zc'' at the centre of mass"),
            Quantity("pitch_acceleration", acc_th, "rad/s^2", "body pitch acceleration theta''"),
            Quantity("front_suspension_deflection", Df, "m", "front suspension deflection zc - a*theta - zuf"),
            Quantity("rear_suspension_deflection", Dr, "m", "rear suspension deflection zc + b*theta - zur"),
            Quantity("front_tire_deflection", zuf - zrf, "m", "front tire deflection zuf - zrf"),
            Quantity("rear_tire_deflection", zur - zrr, "m", "rear tire deflection zur - zrr"),
            Quantity("front_actuator_power", Ff * dDf, "W", "power delivered by the front actuator Ff*(zsf' - zuf')"),
            Quantity("rear_actuator_power", Fr * dDr, "W", "power delivered by the rear actuator Fr*(zsr' - zur')"),
        ],
    )


def scenario() -> Scenario:
    """A bump at highway speed where both axles' travel and actuator limits bind.

    An 8 cm (1 - cos) bump, 3 m long, at 25 m/s (90 km/h), reached by the front wheel at 0.2 s and
    by the rear 2.8 m / 25 m/s = 112 ms later; Ts = 5 ms, Np = 20 (100 ms of preview of the front
    road, which is most of the rear's). Both actuators limited to +-2 kN (hard), both suspension
    deflections to +-6 cm (soft, exact penalty l1 = 1e6 per unit of the limit's width); passive, the
    suspensions deflect by 8.2 cm. The cost
    on comfort (heave acceleration 1 m/s^2, pitch acceleration 1 rad/s^2), road holding (tire
    deflections 5 mm) and travel (4 cm), Bryson-style, with a negligible weight on v. u held over
    Ts (zero-order hold); the car starts at rest on the flat road.
    """
    road = AxleRoad(Bump(height=0.08, length=3.0, speed=25.0, start=0.2), wheelbase=WHEELBASE)
    return Scenario(
        cost=CostWeights(
            Q={},
            R=1.0 / 1e7**2,
            quantities={
                "chassis_acceleration": 1.0,
                "pitch_acceleration": 1.0,
                "front_tire_deflection": 1.0 / 0.005**2,
                "rear_tire_deflection": 1.0 / 0.005**2,
                "front_suspension_deflection": 1.0 / 0.04**2,
                "rear_suspension_deflection": 1.0 / 0.04**2,
            },
        ),
        Ts=0.005,
        duration=1.0,
        Np=20,
        road=road,
        dfff_bandwidth=30.0,
        controller_options={
            # K evaluated at the measured state (one K per horizon): measured on this scenario with the linear
            # state map, J 3054 with 2 + 4 samples at most 2e-9 m beyond the travel limits; along the plan
            # J 3196-3199, 7 + 4 samples at most 2e-10 m (--set hold_update_along=plan chooses it). Both run
            # as one C call per step; at Np = 40 (flatmpc bench, 2026-12-25): 208 us median, max 1.18 ms,
            # J 2241.3 at the state, 270 us, max 1.34 ms, J 2238.0 along the plan (mpc-df-preview); NMPC-IPOPT
            # 24 ms, J 2238.5
            "mpc-df": {"disturbance_model": "preview", "solver": "daqp", "hold_update_along": "state"},
            "mpc-df-preview": {"solver": "daqp"},
        },
        initial_state="flat_origin",
        input_hold="zoh",
        limits={
            "Ff": (-2000.0, 2000.0),
            "Fr": (-2000.0, 2000.0),
            "front_suspension_deflection": (-0.06, 0.06),
            "rear_suspension_deflection": (-0.06, 0.06),
        },
        soft_penalty=(1e6, 1e6),
        description="8 cm bump at 90 km/h under both axles, actuators +-2 kN, travel +-6 cm; cost on heave and "
        "pitch comfort, road holding and travel",
    )
