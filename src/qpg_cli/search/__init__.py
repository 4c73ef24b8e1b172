"""The search, on arrays only (being split into modules: everything is in :mod:`.tables`)."""

from .tables import *  # noqa: F403
from .tables import (  # noqa: F401
    _available_cores,
    stable_order,
)
