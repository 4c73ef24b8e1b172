"""The reference engine: one plain loop over every candidate window, per step.

Kept as the correctness oracle of the fast engine and as the benchmark baseline.
"""

from __future__ import annotations

import numpy as np
from rapidfuzz.distance import Levenshtein

from .grid import TEXT_GRID
from .tables import SearchTables


class ReferenceModality:
    """Per-code minima and the candidates at them, every step, from the plain loop (the
    oracle)."""

    def __init__(self, tables: SearchTables, name: str, features: np.ndarray) -> None:
        self.name = name
        self._minimum, self._tied = reference_minima(tables, features, name)

    def minimum(self, step: int) -> np.ndarray:
        return self._minimum[step]

    def tied(self, step: int, i: int) -> np.ndarray:
        return np.asarray(self._tied[step][i], dtype=np.int64)


def reference_minima(
    tables: SearchTables, features: np.ndarray, modality: str
) -> tuple[np.ndarray, list[list[list[int]]]]:
    """Per-code minima by a plain loop over all candidates, and per step and present code the
    candidates (indices into ``tables.candidates``) at the minimum (the oracle for the bulk
    path)."""
    present_index = {int(c): i for i, c in enumerate(tables.present)}
    n_present = len(tables.present)
    n_steps = len(features)
    minimum = np.zeros((n_steps, n_present), dtype=np.uint8 if modality == "audio" else np.float32)
    tied: list[list[list[int]]] = []
    db_windows = [list(map(int, tables.audio_windows[p])) for p in tables.candidates]
    db_rows = [int(tables.text_index[p]) for p in tables.candidates]
    db_vectors = tables.text_vectors.astype(np.float32) if modality == "text" else None
    scale = np.float32(TEXT_GRID**-2)  # as text_distance: 1 − dot / 2048², in float32
    for s in range(n_steps):
        best: dict[int, tuple[float, list[int]]] = {}
        if modality == "audio":
            query = list(map(int, features[s]))
        else:
            query = np.asarray(features[s], dtype=np.float32)
        for n, p in enumerate(tables.candidates):
            if modality == "audio":
                d: float = Levenshtein.distance(query, db_windows[n])
            else:
                d = float(np.float32(1.0) - np.dot(db_vectors[db_rows[n]], query) * scale)
            code = int(tables.codes[p])
            if code not in best or d < best[code][0]:
                best[code] = (d, [n])
            elif d == best[code][0]:
                best[code][1].append(n)
        at = [[] for _ in range(n_present)]
        for code, (d, ns) in best.items():
            minimum[s, present_index[code]] = d
            at[present_index[code]] = ns
        tied.append(at)
    return minimum, tied
