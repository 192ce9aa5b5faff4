"""State and disturbance estimation: what the controllers receive when the sensors, not the plant, are read.

================================  =====================================================================
name                              what
================================  =====================================================================
``EstimatorOptions``              which filter (``"ekf"``, ``"ukf"``) and its tuning (:mod:`.options`)
``DisturbanceModel``              a disturbance as an integrator chain of it and its derivatives
                                  driven by white noise, or a constant (offset-free control)
``make_estimator``                the filter for a system, its sensors, the plant's hold and a
                                  controller's dbar orders and preview (:mod:`.factory`)
``ExtendedKalmanFilter``          CasADi Jacobians of the RK4 step, one compiled call per step
``UnscentedKalmanFilter``         the scaled unscented transform through the same step
``build_model``                   the augmented, discretized model both use (:mod:`.model`)
``estimation_metrics``            estimation errors and consistency of a run (:mod:`.metrics`)
================================  =====================================================================

The closed loop with an estimator is :func:`flatmpc.simulation.simulate` with
``SimulationOptions(estimator="ekf", sensors=...)`` (the controller then receives the estimated x,
dbar and preview instead of the plant's).
"""

from flatmpc.estimation.factory import Estimator, make_estimator
from flatmpc.estimation.kalman import ExtendedKalmanFilter, KalmanEstimator, UnscentedKalmanFilter
from flatmpc.estimation.metrics import EstimationMetrics, estimation_metrics
from flatmpc.estimation.model import AugmentedModel, build_model
from flatmpc.estimation.options import DisturbanceModel, EstimatorOptions

__all__ = [
    "AugmentedModel",
    "DisturbanceModel",
    "EstimationMetrics",
    "Estimator",
    "EstimatorOptions",
    "ExtendedKalmanFilter",
    "KalmanEstimator",
    "UnscentedKalmanFilter",
    "build_model",
    "estimation_metrics",
    "make_estimator",
]
