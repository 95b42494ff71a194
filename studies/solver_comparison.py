"""``momp study solver-comparison`` as a script: ``python studies/solver_comparison.py --help``.

The study lives in :mod:`momp_opt.studies.solver_comparison`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "solver-comparison", *sys.argv[1:]]))
