"""``momp study rollout-terminal`` as a script: ``python studies/rollout_terminal.py --help``.

The study lives in :mod:`momp_opt.studies.rollout_terminal`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "rollout-terminal", *sys.argv[1:]]))
