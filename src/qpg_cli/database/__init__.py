"""The gesture database: one self-contained HDF5 file holding everything ``qpg match`` needs.

The layout is documented in ``docs/db-format.md``. Everything is a plain numeric or string dataset:
model weights included, nothing is ever unpickled, and the corpus is not needed at match time.

Searchable tables cover the training takes only. Their per-code arrays are indexed by a global
code index ``p`` (the takes' codes concatenated in take order), and each training take's motion is
trimmed to whole codes, so code ``p`` covers database frames ``8p .. 8p+7`` of the per-frame tables.

One module per topic:

- :mod:`.locate`: :func:`locate_database` (``--db``, ``$QPG_DB``, ``./db/``) and
  :func:`open_database` (open and validate);
- :mod:`.schema`: the schema (:data:`~.schema.TABLES`, :data:`~.schema.ATTRIBUTES`,
  :data:`~.schema.CONFIG_KEYS`, :data:`SCHEMA_VERSION`);
- :mod:`.validate`: the check of a file against the schema at open;
- :mod:`.reader`: :class:`GestureDatabase`, the tables of an open file, and
  :class:`ScatteredRows`;
- :mod:`.describe`: :func:`database_summary` and :func:`describe_database`, what ``qpg info``
  reports.
"""

from .describe import database_summary, describe_database, motion_storage
from .locate import locate_database, open_database
from .reader import GestureDatabase, ScatteredRows
from .schema import GROUPS, SCHEMA_VERSION

__all__ = [
    "GROUPS",
    "SCHEMA_VERSION",
    "GestureDatabase",
    "ScatteredRows",
    "database_summary",
    "describe_database",
    "locate_database",
    "motion_storage",
    "open_database",
]
