"""Where results go: checks that --out, --db, --csv, --parquet and --export can be written, before any work.

Each check probes the place by creating a file there (root may write where ``os.access`` says no,
and ``/proc`` or a read-only mount refuse what it allows) and leaves nothing behind: a directory it
had to create for the probe is removed again, so a run that then fails or is stopped leaves no
empty results directory.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from pathlib import Path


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
    a file must be creatable there.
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
    """Why no file can be created in ``directory`` (created for the probe if need be, then removed), or None."""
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
