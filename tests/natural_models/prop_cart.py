"""A rail carriage pushed by a propeller (a test model): thrust kT n|n|, tanh Coulomb friction on the rail.

    m v' = kT n |n| - Fc tanh(v / vs) - c v
    J n' = tau - kQ n |n| - b n

Natural coordinates: position x [m], speed v [m/s], propeller speed n [rev/s]; input the motor torque
tau [N m], limited to +-2 N m. Flat output x (relative degree 3); the decoupling 2 kT |n| / (m J)
vanishes at n = 0: at both rest ends of a rest-to-rest plan (the thrust F = m x'' + friction is 0
there) and wherever a plan reverses the thrust. The torque there is the limit of
tau = J (m x^(3) + dF_friction/dt) / (2 kT |n|) + kQ n |n| + b n, bounded only if the thrust's rate
F' vanishes where F does (n |n| = F / kT): a plan whose thrust crosses zero with F' != 0 needs a
torque growing as 1 / sqrt(|t - t_c|) there, which a sampled check misses between its samples
(the rest-to-rest polynomial over 8 s: within [-0.93, 1.44] N m at 201 samples, -55.8 N m 10 us
from its crossing at t = 4.3034 s).
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.sensors import Sensor


def build() -> FlatSystem:
    x, v, n, tau = (ca.SX.sym(s) for s in ("x", "v", "n", "tau"))
    m, kT, Fc, vs, c, J, kQ, b = (ca.SX.sym(s) for s in ("m", "kT", "Fc", "vs", "c", "J", "kQ", "b"))
    return FlatSystem(
        name="prop_cart",
        description="propeller-driven rail carriage, tanh rail friction",
        states=[Signal(x, "m", "position", (-5.0, 15.0)), Signal(v, "m/s", "speed", (-3.0, 3.0)),
                Signal(n, "rev/s", "propeller speed", (-60.0, 60.0))],
        inputs=[Signal(tau, "N m", "motor torque", (-5.0, 5.0), limits=(-2.0, 2.0))],
        parameters=[Parameter(m, 50.0, "kg", "carriage mass"), Parameter(kT, 0.05, "N s^2", "thrust coefficient"),
                    Parameter(Fc, 5.0, "N", "Coulomb friction"), Parameter(vs, 0.05, "m/s", "friction smoothing"),
                    Parameter(c, 2.0, "N s/m", "viscous friction"), Parameter(J, 0.01, "kg m^2", "rotor inertia"),
                    Parameter(kQ, 0.002, "N m s^2", "drag torque coefficient"),
                    Parameter(b, 1e-4, "N m s", "bearing friction")],
        dynamics=[v, (kT * n * ca.fabs(n) - Fc * ca.tanh(v / vs) - c * v) / m,
                  (tau - kQ * n * ca.fabs(n) - b * n) / J],
        flat_output=[x],
        output_names=["pos"],
        sensors=[Sensor("x", 1e-3, description="laser rangefinder"), Sensor("n", 0.05, description="tachometer")],
    )


def scenario() -> Scenario:
    from flatmpc.references import Setpoint

    return Scenario(
        cost=CostWeights(Q={"x": 10.0, "v": 1.0, "n": 1e-3}, R=1.0),
        Ts=0.05, Np=20, duration=15.0,
        x0={"x": 0.0, "v": 0.0, "n": 0.0},
        road="zero",
        dfff_bandwidth=1.0,
        reference=Setpoint({"pos": [(0.0, 0.0), (0.5, 5.0)]}, transition=8.0),
        description="from rest (n = 0: singular decoupling) to 5 m in 8 s, torque within +-2 N m",
    )
