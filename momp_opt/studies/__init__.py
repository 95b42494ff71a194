"""The studies behind the README's tables and figures, as ``momp study NAME``.

Each module has ``main(argv) -> int`` with its own options (``momp study NAME --help``); the
scripts in the repository's ``studies/`` folder forward to them. Their parsers share
:class:`HelpFormatter`, and their checks of what they are given, made before any mission flies:
:func:`runs_problem` (a run count, the rule of ``momp mc --runs``), :func:`check_output_file` and
:func:`check_destination` (where results go; the command line's ``--out``, ``--db``, ``--csv`` ...
use the same, through :mod:`momp_opt.cli.destinations`), and :func:`write_output` for the file
written at the end.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import shutil
import tempfile
from pathlib import Path


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every study's help: the description as written, and each option's default stated once.

    ``(default: X)`` is appended unless the help already states a default (its text mentions
    "default", e.g. ``(default: all cores)``) or there is none to state (None, False, an empty
    string or list); an option without help text shows just its default. argparse's
    ``ArgumentDefaultsHelpFormatter`` appended one even after a default the text gave, so help
    read ``(default 0) (default: 0)``.
    """

    def _format_action(self, action: argparse.Action) -> str:
        shown = self._default_text(action)
        if not (action.help and action.help.strip()) and shown:
            action = copy.copy(action)  # argparse prints no help line at all for an option without help text
            action.help = f"(default: {shown})"
        return super()._format_action(action)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        shown = self._default_text(action)
        return text if not shown or "default" in text else f"{text} (default: {shown})"

    @staticmethod
    def _default_text(action: argparse.Action) -> str | None:
        """The default as the help shows it (``%`` escaped for argparse's expansion), or None for none."""
        default = action.default
        if not (action.option_strings or action.nargs in ("?", "*")):
            return None  # a required positional has no default
        if default is None or default is False or default is argparse.SUPPRESS or default in ("", [], ()):
            return None
        text = ",".join(map(str, default)) if isinstance(default, list | tuple) else str(default)
        return text.replace("%", "%%")


STUDIES: dict[str, str] = {
    "estimator-consistency": "momp_opt.studies.estimator_consistency",
    "certificate": "momp_opt.studies.certificate",
    "honesty": "momp_opt.studies.honesty",
    "solver-comparison": "momp_opt.studies.solver_comparison",
    "horizon-length": "momp_opt.studies.horizon_length",
    "horizon-v2": "momp_opt.studies.horizon_v2",
    "benchmark-mc": "momp_opt.studies.benchmark_mc",
    "benchmark-executors": "momp_opt.studies.benchmark_executors",
    "nlp-timing": "momp_opt.studies.nlp_timing",
    "benchmark-step": "momp_opt.studies.benchmark_step",
    "benchmark-gsf": "momp_opt.studies.benchmark_gsf",
    "benchmark-long-horizon": "momp_opt.studies.benchmark_long_horizon",
    "reachability": "momp_opt.studies.reachability",
    "rollout-terminal": "momp_opt.studies.rollout_terminal",
}
"""``momp study`` names -> modules."""


# ------------------------------------------------------------------ checks made before any work


def runs_problem(runs: int, option: str = "--runs", *, minimum: int = 1, seed: int | None = None,
                 seed_option: str = "--seed") -> str | None:
    """The refusal of a run count, or None: ``momp mc --runs``'s rule, shared by every study.

    A count from ``minimum`` to :data:`momp_opt.study.MAX_SEEDS_PER_SWEEP` (the most seeds a
    sweep or ``momp mc`` flies; a larger count exhausts memory listing them before any mission
    flies); with ``seed``, the seeds ``seed`` .. ``seed + runs - 1`` must lie in [0,
    :data:`momp_opt.config.MAX_SEED`] too.

    Parameters
    ----------
    runs : int
        The count given.
    option : str
        The option the refusal names.
    minimum : int
        The smallest accepted count (0 for an option where 0 means "off").
    seed : int, optional
        The first seed, when the runs fly seeds ``seed + i``.
    seed_option : str
        The option the seed came from.
    """
    from momp_opt.config import MAX_SEED
    from momp_opt.study.spec import MAX_SEEDS_PER_SWEEP

    if runs < minimum:
        return f"{option} {runs}: must be at least {minimum:,}"
    if runs > MAX_SEEDS_PER_SWEEP:
        return f"{option} {runs}: at most {MAX_SEEDS_PER_SWEEP:,} missions per strategy"
    if seed is not None:
        if seed < 0:
            return f"{seed_option} {seed}: must be >= 0"
        if seed + max(runs, 1) - 1 > MAX_SEED:
            return (f"{seed_option} {seed} with {option} {runs}: the last seed exceeds {MAX_SEED} (the largest seed "
                    "a results database stores)")
    return None


def empty_path_problem(path: str | Path | None, option: str, what: str) -> str | None:
    """The refusal of an empty ``option`` value (``--db ''`` would silently mean a default), or None."""
    if path is not None and not str(path).strip():
        return f"{option} '': an empty path; name the {what}"
    return None


def check_destination(out: Path | str, marker: str, force: bool, option: str = "--out") -> str | None:
    """Why results cannot be written into directory ``out`` (None if they can), checked before work.

    ``out`` must be named (``--out ''`` would be the current directory, mixing results with other
    files; ``--out .`` says so explicitly), be a directory or not exist; one that already holds
    ``marker`` (an earlier run's results) is refused unless ``force``; and it must be writable.
    The probe creates a file there and leaves nothing behind (:func:`_probe_directory`).
    """
    problem = empty_path_problem(out, option, f"results directory ({option} . for the current one)")
    if problem:
        return problem
    out = Path(out)
    if out.exists() and not out.is_dir():
        return f"{option} {out}: exists and is not a directory"
    if marker and (out / marker).exists() and not force:
        return (f"{option} {out}: already holds results ({marker}); choose another {option} or pass --force to "
                "replace them")
    reason = _probe_directory(out)
    return f"{option} {out}: {reason}" if reason else None


def check_output_file(path: str, option: str) -> str | None:
    """Why file ``path`` cannot be written (None if it can), checked before work.

    It must not be a directory, its directory must exist or be creatable (no file in the way), and
    a file must be creatable there. The writer creates a missing directory (:func:`write_output`).
    """
    problem = empty_path_problem(path, option, "file to write")
    if problem:
        return problem
    p = Path(path)
    if p.is_dir():
        return f"{option} {path}: is a directory"
    reason = _probe_directory(p.parent)
    return f"{option} {path}: {reason}" if reason else None


def _probe_directory(directory: Path) -> str | None:
    """Why no file can be created in ``directory`` (created for the probe if need be, then removed), or None.

    The probe creates a file there (root may write where ``os.access`` says no, and ``/proc`` or a
    read-only mount refuse what it allows); a directory it had to create is removed again, so a run
    that then fails or is stopped leaves no empty results directory.
    """
    for parent in [directory, *directory.parents]:
        if parent.exists():
            if not parent.is_dir():
                return f"cannot write there ({str(parent)!r} is a file, not a directory)"
            break
    first_missing = next((p for p in [*reversed(directory.parents), directory] if not p.exists()), None)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".momp-write-probe-"):
            pass
    except OSError as exc:
        return f"cannot write there ({exc.strerror or exc})"
    finally:
        if first_missing is not None:
            with contextlib.suppress(OSError):
                shutil.rmtree(first_missing)
    return None


def write_output(path: str | Path, text: str, option: str) -> str | None:
    """Write ``text`` to file ``path`` at the end of a study, whole or not at all; the refusal line if it fails.

    The directory is created if need be (:func:`check_output_file` allowed a creatable one). A write
    that fails even so (a disk filled meanwhile) leaves no half-written file: the text goes to a new
    temporary file instead and the line says where (or that it is lost).
    """
    from momp_opt.io import write_file

    try:
        write_file(path, lambda p: p.write_text(text))
    except OSError as exc:
        try:
            fd, rescue = tempfile.mkstemp(prefix="momp-study-", suffix=f"-{Path(path).name}")
            with open(fd, "w") as fh:
                fh.write(text)
        except OSError as again:
            kept = f"writing it to a temporary file failed too ({again.strerror or again}): it is lost"
        else:
            kept = f"it was saved to {rescue} instead"
        return f"{option} {path}: writing failed after the run ({exc.strerror or exc}); {kept}"
    return None
