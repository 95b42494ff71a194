"""``momp study nlp-timing`` as a script: ``python studies/nlp_timing.py --help``.

The study lives in :mod:`momp_opt.studies.nlp_timing`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "nlp-timing", *sys.argv[1:]]))
