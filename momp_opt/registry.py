"""Registries of the pluggable pieces: strategies and planners (solvers), by name.

A name maps to a factory. The built-in entries are given as ``"module:attribute"`` strings and
imported on first use, so this module imports nothing and every layer — config validation
included — can ask which names exist. User code adds its own with :meth:`Registry.register`;
``momp ... --plugin MODULE`` (and ``plugins = [...]`` in a sweep file) imports a module that
does, in the command's process and in every worker.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any


class Registry:
    """Names -> factories for one kind of component.

    Parameters
    ----------
    kind : str
        What the entries are (``"strategy"``, ``"solver"``), for error messages.
    builtins : dict of str to str
        Built-in names and their factories as ``"module:attribute"``, resolved lazily.
    """

    def __init__(self, kind: str, builtins: dict[str, str]):
        self.kind = kind
        self._entries: dict[str, Callable[..., Any] | str] = dict(builtins)
        self._builtins = tuple(builtins)

    def register(self, name: str, factory: Callable[..., Any] | None = None, *, replace: bool = False):
        """Add ``factory`` under ``name``; usable as a decorator (``@REGISTRY.register("mine")``).

        Raises
        ------
        ValueError
            If ``name`` is not a plain identifier-like name, or is taken (unless ``replace``; a
            built-in can never be replaced).
        """
        if not isinstance(name, str) or not name.replace("_", "a").replace("-", "a").isalnum():
            raise ValueError(f"{self.kind} name must be letters, digits, '_' or '-', got {name!r}")
        if name in self._builtins or (name in self._entries and not replace):
            raise ValueError(f"{self.kind} {name!r} is already registered")

        def add(f: Callable[..., Any]) -> Callable[..., Any]:
            self._entries[name] = f
            return f

        return add if factory is None else add(factory)

    def unregister(self, name: str) -> None:
        """Remove a user entry (built-ins stay)."""
        if name in self._builtins:
            raise ValueError(f"the built-in {self.kind} {name!r} cannot be removed")
        self._entries.pop(name, None)

    def names(self) -> tuple[str, ...]:
        """Registered names: the built-ins in their fixed order, then user entries in registration order."""
        return tuple(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def get(self, name: str) -> Callable[..., Any]:
        """The factory of ``name``.

        Raises
        ------
        ValueError
            Naming the unknown name and the registered ones.
        """
        try:
            entry = self._entries[name]
        except (KeyError, TypeError):
            raise ValueError(f"{self.kind}: unknown name {name!r} (registered: {', '.join(self._entries)})") from None
        if isinstance(entry, str):
            module, _, attr = entry.partition(":")
            obj: Any = importlib.import_module(module)
            for part in attr.split("."):
                obj = getattr(obj, part)
            entry = self._entries[name] = obj
        return entry


STRATEGIES = Registry("strategy", {
    "naive": "momp_opt.strategies:Strategy",
    "momp": "momp_opt.strategies:Strategy",
    "adaptive": "momp_opt.strategies:Strategy",
})
"""Strategies: ``factory(name, scenario) -> Strategy`` (see :mod:`momp_opt.strategies`)."""

PLANNERS = Registry("solver", {
    "grid": "momp_opt.solvers.grid:make",
    "ipopt": "momp_opt.solvers.nlp:make",
    "sqp": "momp_opt.solvers.nlp:make",
    "scp": "momp_opt.solvers.scp:make",
    "long-horizon": "momp_opt.solvers.long_horizon:make",
    # Its first search can start from greedy tours flown in simulation, so its factory is the mission layer's.
    "planned-arrival": "momp_opt.mission.tours:make",
    # It simulates closed-loop missions (truth, filter, greedy), so it sits in the mission layer.
    "rollout": "momp_opt.mission.rollout:make",
})
"""Planners: ``factory(name, scenario, horizon, model=None) -> Planner`` (see :mod:`momp_opt.solvers.base`)."""

EXECUTORS = ("local", "dask")
"""Executors of the study engine (:mod:`momp_opt.study.executors`): a local process pool or a Dask cluster.
Named here so the command line's parser knows them without importing the engine."""


class PluginError(ImportError):
    """A ``--plugin`` module could not be imported."""


def load_plugins(modules: Sequence[str]) -> None:
    """Import each plugin (which registers its strategies or planners); idempotent.

    A plugin is a module name on ``sys.path`` (``mypkg.strategies``) or the path of a Python file
    (``./mystrategies.py``, made absolute by the command line so workers find it too).

    Raises
    ------
    PluginError
        Naming the plugin and why it failed to import.
    """
    for name in modules:
        try:
            if name.endswith(".py") or "/" in name:
                _import_file(Path(name))
            else:
                importlib.import_module(name)
        except SystemExit as exc:  # sys.exit() at import would end the command silently with its status
            raise PluginError(f"--plugin {name}: cannot import it (it called sys.exit({exc.code!r}) while being "
                              "imported)") from exc
        except Exception as exc:  # any failure of user code must become one clear line
            raise PluginError(f"--plugin {name}: cannot import it ({type(exc).__name__}: {exc})") from exc


def absolute_plugins(plugins: Sequence[str]) -> list[str]:
    """File plugins made absolute (workers may run elsewhere); module names unchanged."""
    return [str(Path(p).resolve()) if p.endswith(".py") or "/" in p else p for p in plugins]


def _import_file(path: Path) -> None:
    import importlib.util
    import sys

    path = path.resolve()
    key = f"momp_plugin_{abs(hash(str(path)))}"
    if key in sys.modules:
        return
    if not path.is_file():
        raise FileNotFoundError(f"no such file {str(path)!r}")
    spec = importlib.util.spec_from_file_location(key, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[key] = module  # dataclasses and pickling resolve classes through sys.modules
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[key]
        raise
