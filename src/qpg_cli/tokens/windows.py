"""Per-code audio token windows, and their forms for the search: what the matcher compares.

Numpy only (no tokenizer, no torch): the search and the database read windows through this
module alone. Code ``q`` (8 motion frames at 60 fps, 2/15 s) starts at token ``(q · 40) // 3``;
its window holds the tokens at one code length's steps around that start
(docs/method.md §3.4, §3.5).
"""

from __future__ import annotations

import numpy as np

from ..constants import TOKENS_PER_CODE_DEN, TOKENS_PER_CODE_NUM

#: Token groups per frame: a window symbol combines a frame's two entries, ``g0 · entries + g1``.
GROUPS = 2
#: Entries per group of vq-wav2vec's shape (2 × 320): the k-means tokens' and the windows' default.
ENTRIES = 320
#: Offset in symbols between a token symbol and its character in :func:`windows_to_strings`;
#: starting at U+10000 keeps every symbol clear of the UTF-16 surrogate range.
CHAR_BASE = 0x10000


def pad_symbol(entries: int = ENTRIES) -> int:
    """The padding symbol ``entries²``, one past the largest real symbol ``entries² - 1``."""
    return entries * entries


PAD_SYMBOL = pad_symbol(ENTRIES)


def code_token(q: np.ndarray | int) -> np.ndarray | int:
    """First token frame of code ``q``: ``(q · 40) // 3`` (integer arithmetic, no drift)."""
    if isinstance(q, int | np.integer):
        return (int(q) * TOKENS_PER_CODE_NUM) // TOKENS_PER_CODE_DEN
    return (np.asarray(q, dtype=np.int64) * TOKENS_PER_CODE_NUM) // TOKENS_PER_CODE_DEN


def window_offsets(span: int = 5) -> np.ndarray:
    """Token offsets of a window: ``±(i · 40) // 3`` for ``i = 0..span``, shape (2·span+1,)."""
    half = (np.arange(1, span + 1) * TOKENS_PER_CODE_NUM) // TOKENS_PER_CODE_DEN
    return np.concatenate([-half[::-1], [0], half]).astype(np.int64)


def audio_windows(
    tokens: np.ndarray, *, n_codes: int, entries: int = ENTRIES, span: int = 5
) -> np.ndarray:
    """Sparse token windows around the start of every code of a recording.

    The window of code ``q`` holds the symbols ``g0 · entries + g1`` at token frames
    ``(q·40)//3 + o`` for the offsets of :func:`window_offsets` (one per code length, ±span codes),
    read from the continuous recording. Frames outside the recording (before its start, after its
    end) get :func:`pad_symbol`, which no real token pair produces. The database and the query
    side both use this function.

    Parameters
    ----------
    tokens : np.ndarray, shape (T, 2)
        Tokens of one whole recording, values in ``0 .. entries-1``.
    n_codes : int
        Number of codes of the recording (windows returned); may reach past the audio's end.
    entries : int
        Entries per group.
    span : int
        Window half-width in codes (5 gives 11 symbols).

    Returns
    -------
    np.ndarray, shape (n_codes, 2·span + 1), int32
    """
    tokens = np.asarray(tokens)
    if tokens.ndim != 2 or tokens.shape[1] != 2:
        raise ValueError(f"tokens must have shape (T, 2), got {tokens.shape}")
    if n_codes < 0:
        raise ValueError("n_codes must be non-negative")
    if tokens.size and (tokens.min() < 0 or tokens.max() >= entries):
        raise ValueError(f"token values must lie in 0..{entries - 1}")
    symbols = tokens[:, 0].astype(np.int64) * entries + tokens[:, 1].astype(np.int64)
    frames = code_token(np.arange(n_codes, dtype=np.int64))[:, None] + window_offsets(span)[None]
    inside = (frames >= 0) & (frames < symbols.shape[0])
    out = np.full(frames.shape, pad_symbol(entries), dtype=np.int64)
    out[inside] = symbols[frames[inside]]
    return out.astype(np.int32)


def windows_to_strings(windows: np.ndarray) -> list[str]:
    """One string per window for rapidfuzz: symbol ``s`` becomes ``chr(s + 0x10000)``.

    Edit distances between the strings equal those between the integer sequences (one character
    per symbol); the offset keeps every character outside the UTF-16 surrogate range.

    Parameters
    ----------
    windows : np.ndarray, shape (N, W)
        Non-negative symbols up to ``0x10FFFF - 0x10000``.

    Returns
    -------
    list of str, length N
    """
    windows = np.asarray(windows)
    if windows.ndim != 2:
        raise ValueError(f"windows must have shape (N, W), got {windows.shape}")
    if windows.size and (windows.min() < 0 or windows.max() > 0x10FFFF - CHAR_BASE):
        raise ValueError("window symbols must lie in 0..0xFFFFF")
    codes = (windows.astype(np.uint32) + CHAR_BASE).astype("<u4")
    # one UTF-32 decode of the whole table is far faster than chr() per symbol
    width = windows.shape[1]
    text = codes.tobytes().decode("utf-32-le")
    return [text[i * width : (i + 1) * width] for i in range(windows.shape[0])]


def windows_pack(windows: np.ndarray) -> bool:
    """Whether every window of ``windows`` (N, W) packs into one int64: ``base ** W < 2 ** 63``
    with ``base`` one past the largest symbol (at most 52 symbols for 11-symbol windows).

    Then the search compares each distinct window once
    (:attr:`qpg_cli.search.SearchTables.distinct_windows`) and needs no symbol index.
    """
    windows = np.asarray(windows)
    return (int(windows.max(initial=0)) + 1) ** windows.shape[1] < 2**63
