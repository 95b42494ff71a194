"""Where results go: checks that --out, --csv, --parquet and --export can be written, before any work."""

from __future__ import annotations

import tempfile
from pathlib import Path


def check_destination(out: Path | str, marker: str, force: bool) -> str | None:
    """Why results cannot be written into directory ``out`` (None if they can), checked before work.

    ``out`` must be named (``--out ''`` would be the current directory, mixing results with other
    files; ``--out .`` says so explicitly), be a directory or not exist; one that already holds
    ``marker`` (an earlier run's results) is refused unless ``force``; and it must be writable
    (probed by creating a file).
    """
    if not str(out).strip():
        return "--out '': an empty path; name the results directory (--out . for the current one)"
    out = Path(out)
    if out.exists() and not out.is_dir():
        return f"--out {out}: exists and is not a directory"
    if (out / marker).exists() and not force:
        return (f"--out {out}: already holds results ({marker}); choose another --out or pass --force to "
                "replace them")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".momp-write-probe-"):
            pass
    except OSError as exc:
        return f"--out {out}: cannot write there ({exc.strerror or exc})"
    return None


def check_output_file(path: str, option: str) -> str | None:
    """Why file ``path`` cannot be written (None if it can), checked before work.

    It must not be a directory, its directory must exist or be creatable (no file in the way), and
    a file must be creatable there (probed: root may write where ``os.access`` says no, and
    ``/proc`` or a read-only mount refuse what it allows).
    """
    if not path:
        return f"{option}: an empty path"
    p = Path(path)
    if p.is_dir():
        return f"{option} {path}: is a directory"
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=p.parent, prefix=".momp-write-probe-"):
            pass
    except OSError as exc:
        return f"{option} {path}: cannot write there ({exc.strerror or exc})"
    return None
