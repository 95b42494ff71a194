"""``momp study estimator-consistency`` as a script: ``python studies/estimator_consistency.py --help``.

The study lives in :mod:`momp_opt.studies.estimator_consistency`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "estimator-consistency", *sys.argv[1:]]))
