"""A plugin that takes long to import (fault injection for tests/test_faults.py).

It writes the file named by ``MOMP_TEST_IMPORT_MARKER`` when its import starts, then sleeps, so a
test can interrupt ``momp`` exactly while it is importing.
"""

import os
import time
from pathlib import Path

marker = os.environ.get("MOMP_TEST_IMPORT_MARKER")
if marker:
    Path(marker).write_text("importing")
time.sleep(float(os.environ.get("MOMP_TEST_IMPORT_SLEEP", "30")))
