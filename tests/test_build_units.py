"""What a controller with a C step compiles (flatmpc/cgen/units.py, FastFunction(lazy=True)).

A controller whose step runs in C compiles none of the Python step's per-step Functions (they stay
lazy; the Python step, engine="python", compiles them at construction), and the C step's templates
are cached objects apart from its generated functions: the solver's one object is shared by every
library, and a second controller of the same sizes with another horizon compiles only its generated
part. Systems: the quarter car's highway_bump (nx 4, nu 1) and our own drag cart
(tests/models_rows/drag_cart.py, other sizes).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.compiled import codegen
from flatmpc.experiment import Experiment

HERE = Path(__file__).parent
needs_cc = pytest.mark.skipif(codegen.find_compiler()[0] is None, reason="no C compiler")
pytestmark = [pytest.mark.compiled, needs_cc]


def _built(c: object) -> list[str]:
    return [ff.function.name() for ff in c._python_step_functions() if ff._pending is None]


@pytest.mark.parametrize(("model", "scenario", "Np", "some"), [
    ("quarter_car", "highway_bump", 5, {"mpcdf_hold_jac_plan", "mpcdf_zoh_samples", "mpcdf_alpha_lin_map"}),
    pytest.param(str(HERE / "natural_models" / "maglev.py"), "coil_start", 10,  # a nonlinear state map: the
                 {"mpcdf_plan_lin", "mpcdf_plan_samples", "mpcdf_plan_states", "hold_expm_3x1x0_s0_n10"},  # iterations'
                 marks=pytest.mark.slow),  # its own C step's compile: over 10 s
])
def test_the_c_step_compiles_none_of_the_python_steps_functions(model: str, scenario: str, Np: int,
                                                                some: set[str]) -> None:
    exp = Experiment.from_model(model, scenario=scenario, duration=0.25)
    cc = exp.make_controller("mpc-df", Np=Np, engine="c")
    cp = exp.make_controller("mpc-df", Np=Np, engine="python")
    assert cc.engine == "c" and cp.engine == "python"
    names = {ff.function.name() for ff in cp._python_step_functions()}
    assert some <= names, names
    assert _built(cc) == [] and sorted(_built(cp)) == sorted(names)
    assert all(ff.mode == "compiled" for ff in cp._python_step_functions())
    rc, rp = exp.run(cc), exp.run(cp)
    assert _built(cc) == []  # the closed loop did not call them either
    assert np.max(np.abs(rc.u - rp.u)) <= 1e-9 * np.max(np.abs(rp.u))


@pytest.mark.slow
def test_the_templates_compile_into_shared_objects(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Fresh cache: the first C step with rows compiles DAQP's 2 objects and the templates' 3 (the QP, the
    condensing, the rest), another horizon of the same system none, another system of other sizes 2 (the QP's
    object is shared)."""
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(codegen, "_LOADED", {})

    def objects_compiled(model: str, scenario: str | None, Np: int) -> int:
        exp = Experiment.from_model(model, scenario=scenario, duration=0.1)
        n = len(codegen.build_log)
        c = exp.make_controller("mpc-df", Np=Np, engine="c")
        assert c.engine == "c"
        (log,) = [b for b in codegen.build_log[n:] if b["what"] == "the MPC-DF step with rows"]
        return int(log["objects_compiled"])

    assert objects_compiled("quarter_car", "highway_bump", 5) == 5
    assert objects_compiled("quarter_car", "highway_bump", 7) == 0
    assert objects_compiled(str(HERE / "models_rows" / "drag_cart.py"), None, 5) == 2
    assert len(list((tmp_path / "compiled").glob("obj_*.o"))) == 7
