"""Discrete audio tokens at 100 Hz: the tokenizer interface and the registry of stored kinds.

QPGesture describes speech by vq-wav2vec tokens (two groups of entries per 10-ms frame); their
weights cannot be had offline, so qpg learns its own tokenizer from the corpus audio, behind the
:class:`AudioTokenizer` protocol, so that a pretrained one can be added later without touching
the matcher (docs/method.md §3). The package, one topic per module:

- :mod:`.frames`: the per-frame audio features both tokenizers read;
- :mod:`.stroke`: the default tokenizer, a prosody classifier taught by the corpus's hand
  strokes (2 groups × 3 entries; numpy, and torch for its training in :mod:`.stroke_training`);
- :mod:`.kmeans`: k-means codes of vq-wav2vec's shape (2 groups × 320 entries);
- :mod:`.windows`: the per-code token windows the search compares (numpy only);
- :mod:`.stored`: the error for a tokenizer's missing or inconsistent stored arrays.

The tokenizers import nothing from this module, and this module imports the stroke tokenizer
only when a stored tokenizer is rebuilt: the search and the database read windows through
:mod:`.windows` without loading torch.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import DatabaseError
from .kmeans import KMeansAudioTokenizer

__all__ = ["AudioTokenizer", "tokenizer_from_arrays", "tokenizer_kinds"]


@runtime_checkable
class AudioTokenizer(Protocol):
    """What the database and the matcher need from an audio tokenizer.

    Attributes
    ----------
    name : str
        Identifies the kind of tokenizer (and its feature design) in a database's config.
    rate : int
        Tokens per second (100).
    groups : int
        Token groups per frame (2).
    entries : int
        Entries per group (320); a frame's symbol is ``g0 * entries + g1``.
    """

    name: str
    rate: int
    groups: int
    entries: int

    def tokenize(self, wav: np.ndarray) -> np.ndarray:
        """Tokens of a 16-kHz mono recording ``(S,)``, shape ``(S // 160, groups)``, int32."""
        ...

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything needed to rebuild the tokenizer, as plain numeric arrays."""
        ...

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> AudioTokenizer:
        """Rebuild a tokenizer from :meth:`to_arrays` output."""
        ...


def tokenizer_kinds() -> dict[str, type]:
    """Every tokenizer kind this version reads, by its ``name`` (a database's config)."""
    # here, not at the top: this package is imported by every user of tokens.windows (the
    # search, the database), which need neither tokenizer's feature code
    from .stroke import StrokeAudioTokenizer

    return {cls.name: cls for cls in (KMeansAudioTokenizer, StrokeAudioTokenizer)}


def tokenizer_from_arrays(name: str, arrays: dict[str, np.ndarray]) -> AudioTokenizer:
    """Rebuild a stored tokenizer of kind ``name`` (a database's config) from its arrays.

    Raises
    ------
    DatabaseError
        For an unknown tokenizer kind.
    """
    kinds = tokenizer_kinds()
    try:
        kind = kinds[name]
    except KeyError:
        raise DatabaseError(
            f"audio tokenizer {name!r} is unknown to this version (knows {sorted(kinds)})",
            hint="rebuild the database with this version's qpg build-db",
        ) from None
    return kind.from_arrays(arrays)
