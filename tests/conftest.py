"""Shared fixtures: a fixed-seed rng and the real sample files (skipped when absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SAMPLES = Path(__file__).resolve().parents[1].parent / "shared" / "samples"


@pytest.fixture(scope="session", autouse=True)
def _one_torch_thread():
    """The test models are tiny: one torch thread (with flush-to-zero) is faster, also when the
    machine is busy, and FTZ only reaches the calling thread (see build/api.py)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    yield
    torch.set_num_threads(threads)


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


@pytest.fixture(scope="session")
def demo_corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small demo corpus: one speaker, 10 takes of 40 s (8 train, 1 val, 1 test)."""
    from qpg_cli.demo_corpus import write_demo_corpus

    root = tmp_path_factory.mktemp("demo") / "demo"
    write_demo_corpus(root, speakers=1, takes=10, seconds=40.0, seed=0)
    return root


@pytest.fixture(scope="session")
def demo_db(demo_corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A database built from :func:`demo_corpus` with the ``tiny`` preset (built once)."""
    from qpg_cli.build import build_database

    out = tmp_path_factory.mktemp("db") / "demo.h5"
    build_database(demo_corpus, out=out, preset="tiny", seed=0, progress=False)
    return out


@pytest.fixture(scope="session")
def beat_motion():
    """8 s of a demo take on the BEAT skeleton at 60 fps, as qpg match writes it (the source
    motion of the retargeting tests)."""
    from retarget_helpers import beat_source

    return beat_source(seconds=8.0)
