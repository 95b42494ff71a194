"""``momp study benchmark-gsf`` as a script: ``python studies/benchmark_gsf.py --help``.

The study lives in :mod:`momp_opt.studies.benchmark_gsf`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "benchmark-gsf", *sys.argv[1:]]))
