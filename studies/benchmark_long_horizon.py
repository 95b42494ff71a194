"""``momp study benchmark-long-horizon`` as a script: ``python studies/benchmark_long_horizon.py --help``.

The study lives in :mod:`momp_opt.studies.benchmark_long_horizon`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "benchmark-long-horizon", *sys.argv[1:]]))
