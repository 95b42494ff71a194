"""Compiled (C) objective functions of the NLP planners, cached on disk and in the process.

The objective of (39) summed over the horizon, with its belief rollout (3)-(5), (13)-(14), is an
SX expression of a few thousand operations at N = 10; CasADi's virtual machine evaluates it (and
its derivatives) several times slower than the same code compiled. :func:`compiled_function`
generates C for a function and its derivatives once per scenario shape, compiles it with gcc into
:func:`jit_cache_dir` and loads it with :func:`casadi.external`, in this and every later process.

Whether the NLP planners use it is the setting ``planner.nlp.jit`` (:class:`momp_opt.config.NLPSettings`);
the environment variable :data:`JIT_ENV` (``MOMP_NLP_JIT``), when set, overrides it
(:func:`jit_enabled`).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

#: Environment variable that, when set, overrides ``planner.nlp.jit`` (``1`` = on, anything else = off).
JIT_ENV = "MOMP_NLP_JIT"
#: Environment variable naming the cache directory of the compiled objectives.
JIT_CACHE_ENV = "MOMP_JIT_CACHE"
#: Compiler flags of the compiled objective (gcc); part of the cache key.
JIT_FLAGS = ("-O1", "-fPIC", "-shared")
#: Bump when the generated objective changes shape, to invalidate cached libraries.
JIT_VERSION = "1"
_EXTERNALS: dict[str, ca.Function] = {}


def jit_enabled(default: bool) -> bool:
    """Whether to compile: ``$MOMP_NLP_JIT == "1"`` when the variable is set (non-empty), else ``default``.

    Parameters
    ----------
    default : bool
        The configured value (``planner.nlp.jit``, or a planner's ``jit`` argument).
    """
    env = os.environ.get(JIT_ENV, "")
    return env == "1" if env else bool(default)


def jit_cache_dir() -> Path:
    """Directory of the compiled objectives: ``$MOMP_JIT_CACHE`` or ``~/.cache/momp_opt/jit``."""
    return Path(os.environ.get(JIT_CACHE_ENV, Path.home() / ".cache" / "momp_opt" / "jit"))


def compiled_function(fn: ca.Function, key: str, second_order: bool = False) -> ca.Function:
    """``fn`` (SX, scalar output) as compiled C with its Jacobian and reverse derivative, cached on disk.

    The library is ``jit_cache_dir() / <name>_<hash>.so`` with the hash of ``key`` (which must
    identify the function's mathematics: scenario model, horizon, blocking, code version), the
    CasADi version and :data:`JIT_FLAGS`; it is compiled once with gcc (minutes for N = 10) and
    loaded with :func:`casadi.external` afterwards, also by other processes. Compiling writes to a
    temporary directory and renames atomically, so concurrent processes do not see partial files.

    A :func:`casadi.external` function has only the derivatives compiled into its library. With
    ``second_order`` the library also holds the forward derivative of the reverse derivative
    (``fwd1_adj1_<name>``, forward-over-reverse), which CasADi differentiates the gradient with to
    build the exact Hessian of the Lagrangian (IPOPT / SQP with ``hessian="exact"``); a separate
    library (its own hash), so first-order users do not compile it.

    Parameters
    ----------
    fn : casadi.Function
    key : str
    second_order : bool, optional
        Also compile the second derivatives (default False).

    Returns
    -------
    casadi.Function (external)
    """
    parts = [key, ca.__version__, " ".join(JIT_FLAGS), JIT_VERSION] + (["fwd1_adj1"] if second_order else [])
    h = hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]
    name = fn.name()
    lib = jit_cache_dir() / f"{name}_{h}.so"
    if str(lib) in _EXTERNALS:
        return _EXTERNALS[str(lib)]
    if not lib.is_file():
        lib.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
            cg = ca.CodeGenerator(f"{name}.c")
            cg.add(fn)
            cg.add(fn.jacobian())
            adj = fn.reverse(1)
            cg.add(adj)
            if second_order:
                cg.add(adj.forward(1))
            cg.generate(tmp + os.sep)
            out = Path(tmp) / f"{name}.so"
            gcc = shutil.which("gcc") or "gcc"
            subprocess.run([gcc, *JIT_FLAGS, str(Path(tmp) / f"{name}.c"), "-o", str(out), "-lm"], check=True)
            os.replace(out, lib)
    ext = ca.external(name, str(lib))
    _EXTERNALS[str(lib)] = ext
    return ext


__all__ = ["JIT_CACHE_ENV", "JIT_ENV", "JIT_FLAGS", "JIT_VERSION", "compiled_function", "jit_cache_dir", "jit_enabled"]
