"""The text grid: context vectors as small integers (:func:`to_text_grid`), which makes every
float32 dot product exact whatever the summation order, so that both engines' text distances
agree bit for bit."""

from __future__ import annotations

import numpy as np

TEXT_GRID = 2048


def to_text_grid(vectors: np.ndarray) -> np.ndarray:
    """Unit vectors as integers on the text grid: ``round(2048 · x)``, int16.

    The dot product of two grid vectors is an integer, and so is every partial sum of it; by
    Cauchy-Schwarz they stay below 2058² < 2²⁴ in magnitude, which float32 represents exactly.
    Dot products are then exact and independent of summation order (BLAS blocking, FMA), so every
    engine computes the same distances. The rounding changes a cosine by ~1e-4.

    Parameters
    ----------
    vectors : (..., E) array
        L2-normalised vectors.

    Returns
    -------
    (..., E) int16
    """
    scaled = np.round(np.asarray(vectors, dtype=np.float64) * TEXT_GRID)
    return np.clip(scaled, -TEXT_GRID, TEXT_GRID).astype(np.int16)


def text_distance(products: np.ndarray) -> np.ndarray:
    """Cosine distance from integer dot products of grid vectors: ``1 − products / 2048²``.

    Both factors are exact in float32 (see :func:`to_text_grid`), so every engine and every
    summation order gives the same distance.
    """
    return np.float32(1.0) - np.asarray(products, np.float32) * np.float32(TEXT_GRID**-2)
