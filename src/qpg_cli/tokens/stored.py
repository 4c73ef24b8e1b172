"""Reading an audio tokenizer back from a database's arrays: the one error every kind raises.

Its own module so that each tokenizer (and the registry in ``tokens/__init__``) can use it
without importing the others.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from ..errors import DatabaseError


@contextmanager
def stored_tokenizer_tables() -> Iterator[None]:
    """Around a tokenizer's ``from_arrays``: a missing array (KeyError) or arrays that do not fit
    together (ValueError) become one :class:`~qpg_cli.errors.DatabaseError`."""
    try:
        yield
    except KeyError as exc:
        raise DatabaseError(
            f"audio tokenizer table {exc.args[0]!r} is missing",
            hint="rebuild the database with qpg build-db",
        ) from None
    except ValueError as exc:
        raise DatabaseError(f"audio tokenizer tables are inconsistent: {exc}") from None
