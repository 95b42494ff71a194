"""``momp study horizon-length`` as a script: ``python studies/horizon_length.py --help``.

The study lives in :mod:`momp_opt.studies.horizon_length`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "horizon-length", *sys.argv[1:]]))
