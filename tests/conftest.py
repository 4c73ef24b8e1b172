"""Shared fixtures: a fixed-seed rng and the real sample files (skipped when absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SAMPLES = Path(__file__).resolve().parents[1].parent / "shared" / "samples"


@pytest.fixture
def rng() -> np.random.Generator:
    """A fixed-seed random generator, so every test is reproducible."""
    return np.random.default_rng(20230617)


@pytest.fixture
def samples() -> Path:
    """The folder of real BEAT and other speech samples; the test is skipped without it."""
    if not SAMPLES.is_dir():
        pytest.skip(f"sample files not found at {SAMPLES}")
    return SAMPLES
