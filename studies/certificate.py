"""``momp study certificate`` as a script: ``python studies/certificate.py --help``.

The study lives in :mod:`momp_opt.studies.certificate`; this file only forwards its arguments.
"""

import sys

from momp_opt.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["study", "certificate", *sys.argv[1:]]))
