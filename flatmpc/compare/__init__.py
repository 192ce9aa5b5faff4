"""Run several controllers on one scenario and compare them: metrics, closed-loop cost, step time.

Call contract
-------------
::

    res = compare("quarter_car", ["mpc-df", "nmpc-ipopt", "nmpc-sqp", "dfff", "passive"], road="paper")
    print(res.table())
    res.write("results/")          # <stem>.json, <stem>.csv, <stem>_trajectories.png

Every controller is built from the model's ``scenario()`` through the registry
(:func:`flatmpc.controllers.registry.make_controller`), so all of them share Ts, Np, the cost
(Q, R) and the v bounds, and is simulated on the same road, duration and initial state with the
same plant (:func:`flatmpc.simulation.simulate`, RK4 with 4 substeps, zero-order hold).

Per controller the comparison records

* the metrics of :func:`flatmpc.metrics.compute_metrics` (peak and RMS of every performance
  quantity of the model, for the quarter car the paper's four plus actuator force, power and
  wheel acceleration; the ISO 2631-1 W_k-weighted RMS of the chassis acceleration; actuator
  energy);
* the closed-loop cost ``J = sum_k x_k' Q x_k + v_k' R v_k + q_k' W q_k`` (with a reference,
  ``compare(reference=...)`` or the scenario's, the errors x_k - x_ref,k and v_k - v_ref,k are
  weighed, and each run's tracking metrics are kept in ``ComparisonResult.tracking``)
  (:func:`flatmpc.metrics.closed_loop_cost`) with the scenario's Q, R and quantity weights W
  (``CostWeights.quantities``, on the quantities logged at (x_k, u_k, d_k)), where
  v_k = ``flat_input(x_k, u_k, dbar_k)`` is computed from the logged state, input and road for
  **every** controller (for MPC-DF and NMPC this equals their own v at the sample; for passive
  or DF-FF it is the v their input amounts to), so J puts all on one scale;
* the controller time per step measured by the simulator: median, 99th percentile, maximum and
  the share of steps over the real-time budget (default Ts);
* the wall time of building the controller and of the run, and the step statuses and events;
* with an estimator (``compare(estimator="ekf")``, the scenario's), the estimation metrics of
  :func:`flatmpc.estimation.estimation_metrics` (RMS error per estimated entry, the share within
  3 sigma, NEES) and the estimator's own step time, reported apart from the controller's.

A run that diverges is kept up to the divergence (``keep_going_on_divergence``) and marked. A
controller that refuses the configuration when it is built (a ConfigurationError, e.g. MPC-DF
and a limit on a quantity nonlinear in the state) is not run: ``ComparisonResult.refused`` holds
it with the error's message (:class:`RefusedController`), the table, CSV and JSON show it as
"refused", and the other controllers run. An option value it refuses (``overrides``) is a usage
error instead (:mod:`flatmpc.compare.build`).
"""

from __future__ import annotations

from flatmpc.compare.result import ComparisonResult, ControllerRun, RefusedController, StepTiming
from flatmpc.compare.run import DEFAULT_CONTROLLERS, DEFAULT_INPUT_HOLD, compare, flat_input_along, road_length

__all__ = ["DEFAULT_CONTROLLERS", "DEFAULT_INPUT_HOLD", "ComparisonResult", "ControllerRun", "RefusedController",
           "StepTiming", "compare", "flat_input_along", "road_length"]
