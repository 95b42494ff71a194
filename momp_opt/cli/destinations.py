"""Where results go: checks that --out, --db, --csv, --parquet and --export can be written, before any work.

Each check probes the place by creating a file there (root may write where ``os.access`` says no,
and ``/proc`` or a read-only mount refuse what it allows) and leaves nothing behind: a directory it
had to create for the probe is removed again, so a run that then fails or is stopped leaves no
empty results directory.

The checks live in :mod:`momp_opt.studies`, a layer below the command line, so that the studies
(``momp study NAME --json / --out``) check their destinations with the very same code
(``tests/test_architecture.py`` keeps every module from importing a layer above its own).
"""

from __future__ import annotations

from momp_opt.studies import check_destination, check_output_file, empty_path_problem

__all__ = ["check_destination", "check_output_file", "empty_path_problem"]
