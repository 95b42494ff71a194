"""``python -m momp_opt.cli`` is ``momp``."""

from momp_opt.cli import main

raise SystemExit(main())
