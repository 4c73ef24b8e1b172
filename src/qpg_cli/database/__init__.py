"""The gesture database: one self-contained HDF5 file holding everything ``qpg match`` needs.

The layout is documented in ``docs/db-format.md``. Everything is a plain numeric or string dataset:
model weights included, nothing is ever unpickled, and the corpus is not needed at match time.

Searchable tables cover the training takes only. Their per-code arrays are indexed by a global
code index ``p`` (the takes' codes concatenated in take order), and each training take's motion is
trimmed to whole codes, so code ``p`` covers database frames ``8p .. 8p+7`` of the per-frame tables.
"""

from .reader import (
    GROUPS,
    SCHEMA_VERSION,
    GestureDatabase,
    ScatteredRows,
    database_summary,
    describe_database,
    locate_database,
    motion_storage,
    open_database,
)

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
