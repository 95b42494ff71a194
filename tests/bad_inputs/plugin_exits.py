"""A --plugin module that calls sys.exit(3) while being imported (it must be one line, exit status 2)."""

import sys

sys.exit(3)
