"""``momp study reachability`` as a script: ``python studies/reachability.py --help``.

The study lives in :mod:`momp_opt.studies.reachability`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "reachability", *sys.argv[1:]]))
