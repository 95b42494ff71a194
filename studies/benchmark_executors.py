"""``momp study benchmark-executors`` as a script: ``python studies/benchmark_executors.py --help``.

The study lives in :mod:`momp_opt.studies.benchmark_executors`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "benchmark-executors", *sys.argv[1:]]))
