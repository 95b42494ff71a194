"""``momp study horizon-v2`` as a script: ``python studies/horizon_v2.py --help``.

The study lives in :mod:`momp_opt.studies.horizon_v2`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "horizon-v2", *sys.argv[1:]]))
