"""Kept for compatibility: the study engine moved to :mod:`momp_opt.study`; import from there."""

from momp_opt.study import *  # noqa: F403
from momp_opt.study import __all__  # noqa: F401
