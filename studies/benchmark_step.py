"""``momp study benchmark-step`` as a script: ``python studies/benchmark_step.py --help``.

The study lives in :mod:`momp_opt.studies.benchmark_step`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "benchmark-step", *sys.argv[1:]]))
