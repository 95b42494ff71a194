"""``momp study benchmark-mc`` as a script: ``python studies/benchmark_mc.py --help``.

The study lives in :mod:`momp_opt.studies.benchmark_mc`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "benchmark-mc", *sys.argv[1:]]))
