"""Load a model file by bundled name (``quarter_car``) or by path (``models/quarter_car.py``).

A model file is a plain Python file that defines

* ``build() -> FlatSystem`` (required): the symbolic system with its candidate flat output;
* ``scenario() -> Scenario`` (optional): the default closed-loop experiment;
* ``scenarios() -> dict[str, Scenario]`` (optional): further named scenarios, chosen with
  ``--scenario NAME`` (``scenario()`` stays the default; it is also listed as ``"default"``
  unless ``scenarios()`` names one so);
* ``COMMAND_SCENARIOS: dict[str, str]`` (optional): the scenario a command uses by default,
  e.g. ``{"compare": "highway_bump", "bench": "highway_bump"}`` (others use ``scenario()``).

The bundled models live in the repository's ``models/`` folder and are shipped inside the wheel
as ``flatmpc/_models`` (see ``pyproject.toml``), so a non-editable install finds them from any
working directory.
"""

from __future__ import annotations

import importlib.util
import sys
import traceback
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType, ModuleType
from typing import NoReturn

from flatmpc.errors import ConfigurationError, FlatMPCError, ModelNotFoundError, reraise_interrupt
from flatmpc.scenario import Scenario
from flatmpc.system import FlatSystem

__all__ = ["LoadedModel", "bundled_models", "load_model", "models_dir"]


def models_dir() -> Path:
    """Folder of the bundled model files (inside the installed package, else the repository)."""
    here = Path(__file__).resolve().parent
    shipped = here / "_models"
    if shipped.is_dir():
        return shipped
    return here.parent / "models"


def bundled_models() -> list[str]:
    """Names of the bundled models, sorted."""
    d = models_dir()
    if not d.is_dir():
        return []
    return sorted(p.stem for p in d.glob("*.py") if not p.name.startswith("_"))


@dataclass(frozen=True, eq=False)
class LoadedModel:
    """A model file's system and scenario.

    Attributes
    ----------
    name : str
        The model's name (file stem).
    path : pathlib.Path
        The file it was loaded from.
    system : FlatSystem
        ``build()``'s result.
    scenario : Scenario or None
        ``scenario()``'s result, or None when the file defines none.
    module : types.ModuleType
        The loaded module (for model-specific extras).
    """

    name: str
    path: Path
    system: FlatSystem
    scenario: Scenario | None
    module: ModuleType
    scenarios: Mapping[str, Scenario] = field(default_factory=dict)
    command_scenarios: Mapping[str, str] = field(default_factory=dict)

    def scenario_names(self) -> list[str]:
        """Names accepted by :meth:`select_scenario`."""
        return list(self.scenarios)

    def select_scenario(self, name: str | None = None, command: str | None = None) -> Scenario | None:
        """The scenario called ``name``; without a name, the command's default, else ``scenario()``.

        Raises
        ------
        UnknownOptionError
            No scenario of that name (the message lists the valid ones).
        """
        from flatmpc.errors import UnknownOptionError

        if name is None and command is not None:
            name = self.command_scenarios.get(command)
        if name is None:
            return self.scenario
        if name not in self.scenarios:
            raise UnknownOptionError(f"scenario of model {self.name!r}", name, self.scenario_names(),
                                     hint="Define it in the model file's scenarios().")
        return self.scenarios[name]


def _resolve(model: str | Path) -> Path:
    s = str(model)
    looks_like_path = s.endswith(".py") or "/" in s or "\\" in s
    if looks_like_path:
        p = Path(s).expanduser()
        if not p.is_file():
            raise ModelNotFoundError(
                "model file", s, bundled_models(), hint="Give an existing .py file or one of the bundled names."
            )
        return p.resolve()
    p = models_dir() / f"{s}.py"
    if not p.is_file():
        raise ModelNotFoundError("model", s, bundled_models(), hint="Or give the path of a model file (.py).")
    return p


def load_model(model: str | Path) -> LoadedModel:
    """Load a model by bundled name or file path.

    Raises
    ------
    ModelNotFoundError
        No bundled model of that name and no such file (the message lists the bundled ones).
    ConfigurationError
        The file defines no ``build()`` or it does not return a FlatSystem.
    """
    path = _resolve(model)
    mod_name = f"flatmpc_model_{path.stem}_{abs(hash(str(path)))}"
    spec = importlib.util.spec_from_file_location(mod_name, path)
    if spec is None or spec.loader is None:
        raise ConfigurationError(f"cannot import model file {path}.")
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module
    # the model's own folder importable while it loads, as for a script run from there (a sibling module
    # with shared parameters or helpers)
    folder = str(path.parent)
    added = folder not in sys.path
    if added:
        sys.path.insert(0, folder)
    try:
        spec.loader.exec_module(module)
    except BaseException as exc:
        sys.modules.pop(mod_name, None)
        _reraise_user_error(exc, path, "while importing it")
    finally:
        if added and folder in sys.path:
            sys.path.remove(folder)
    build = getattr(module, "build", None)
    if not callable(build):
        raise ConfigurationError(
            f"model file {path} defines no build() function. Add `def build() -> FlatSystem: ...`."
        )
    try:
        system = build()
    except BaseException as exc:
        _reraise_user_error(exc, path, "in build()")
    if not isinstance(system, FlatSystem):
        raise ConfigurationError(f"{path}: build() must return a flatmpc.FlatSystem, returned {type(system).__name__}.")
    scen_fn = getattr(module, "scenario", None)
    try:
        scenario = scen_fn() if callable(scen_fn) else None
    except BaseException as exc:
        _reraise_user_error(exc, path, "in scenario()")
    if scenario is not None and not isinstance(scenario, Scenario):
        raise ConfigurationError(
            f"{path}: scenario() must return a flatmpc.Scenario, returned {type(scenario).__name__}."
        )
    named: dict[str, Scenario] = {}
    if scenario is not None:
        named["default"] = scenario
    many = getattr(module, "scenarios", None)
    if callable(many):
        try:
            extra = many()
        except FlatMPCError:
            raise
        except Exception as exc:
            _reraise_user_error(exc, path, "in scenarios()")
        if not isinstance(extra, Mapping) or not all(
            isinstance(k, str) and isinstance(v, Scenario) for k, v in extra.items()
        ):
            raise ConfigurationError(
                f"{path}: scenarios() must return a dict of name -> flatmpc.Scenario, returned {extra!r:.200}."
            )
        named.update(extra)
    cmd = getattr(module, "COMMAND_SCENARIOS", {}) or {}
    if not isinstance(cmd, Mapping) or any(v not in named for v in cmd.values()):
        raise ConfigurationError(
            f"{path}: COMMAND_SCENARIOS must map command names to scenario names of scenarios() "
            f"({', '.join(named) or 'none'}), received {cmd!r}."
        )
    return LoadedModel(name=path.stem, path=path, system=system, scenario=scenario, module=module,
                       scenarios=MappingProxyType(named), command_scenarios=MappingProxyType(dict(cmd)))


def _reraise_user_error(exc: BaseException, path: Path, doing: str) -> NoReturn:
    """Raise ``exc`` again as one message naming the model file, the line and the error.

    flatmpc's own errors (e.g. a NameClashError from FlatSystem) and KeyboardInterrupt /
    SystemExit pass through unchanged; anything else (a syntax error, a failing import, an
    exception in ``build()``) becomes a :class:`~flatmpc.errors.ConfigurationError` whose
    ``__cause__`` keeps the original traceback.
    """
    reraise_interrupt(exc)
    if isinstance(exc, FlatMPCError | SystemExit):
        raise exc
    line: int | None = None
    if isinstance(exc, SyntaxError) and exc.filename and Path(exc.filename).resolve() == path:
        line = exc.lineno
    else:
        for frame in traceback.extract_tb(exc.__traceback__):
            if Path(frame.filename).resolve() == path:
                line = frame.lineno
    where = f"{path}:{line}" if line is not None else str(path)
    detail = exc.msg if isinstance(exc, SyntaxError) else str(exc)
    detail = " ".join(str(detail).split()) or "(no message)"
    raise ConfigurationError(
        f"{where}: error in the model file ({doing}): {type(exc).__name__}: {detail}. Fix the model file "
        "(run with --debug for the full traceback)."
    ) from exc
