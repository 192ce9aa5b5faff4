"""The benchmark harness: controller step times over the closed-loop scenario, each checked.

One idea per module:

=================  ==========================================================================
module             what it holds
=================  ==========================================================================
``specs``          case specs ``NAME[@KEY=VALUE...]`` (row keys ``scenario``, ``hold``,
                   ``box``), the default suite, :class:`BenchOptions`
``runner``         :func:`run_bench`: build, instrumented run 0, interleaved timed runs, the
                   inner loop's input-map evaluations timed into the step
``checks``         closed-loop figures and the correctness check of every row
``report``         :class:`StepStats`, :class:`CaseResult`, :class:`BenchReport` (table, JSON, plot)
``targets``        the performance targets evaluated on a report
``qp_cases``       box-active QPs recorded from closed-loop steps, every backend replayed on them
``scaling``        :func:`run_scaling`: step time against the horizon Np
``machine``        :func:`machine_info`: where a run was measured
=================  ==========================================================================

The command line is ``flatmpc bench`` (:mod:`flatmpc.cli.bench`); the recorded runs and the
JSON schema are in ``benchmarks/README.md``.
"""

from flatmpc.bench.checks import CorrectnessCheck, closed_loop_figures, compare_figures
from flatmpc.bench.machine import MachineInfo, machine_info
from flatmpc.bench.qp_cases import BoxQPSequence, ReplayResult, binding_bounds, record_qp_sequence, replay_qp_sequence
from flatmpc.bench.report import BenchReport, CaseResult, StepStats
from flatmpc.bench.runner import run_bench
from flatmpc.bench.scaling import ScalingOptions, ScalingPoint, ScalingReport, run_scaling
from flatmpc.bench.specs import (
    ROW_KEYS,
    BenchOptions,
    CaseSpec,
    expand_specs,
    quick_specs,
    reference_spec,
    suite_specs,
)
from flatmpc.bench.targets import DEFAULT_TARGETS, Target, TargetResult, evaluate_targets

__all__ = [
    "DEFAULT_TARGETS",
    "ROW_KEYS",
    "BenchOptions",
    "BenchReport",
    "BoxQPSequence",
    "CaseResult",
    "CaseSpec",
    "CorrectnessCheck",
    "MachineInfo",
    "ReplayResult",
    "ScalingOptions",
    "ScalingPoint",
    "ScalingReport",
    "StepStats",
    "Target",
    "TargetResult",
    "binding_bounds",
    "closed_loop_figures",
    "compare_figures",
    "evaluate_targets",
    "expand_specs",
    "machine_info",
    "quick_specs",
    "record_qp_sequence",
    "reference_spec",
    "replay_qp_sequence",
    "run_bench",
    "run_scaling",
    "suite_specs",
]
