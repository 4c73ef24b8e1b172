"""``qpg match`` starts without the heavy libraries that only building a database needs.

Importing torch, sentence-transformers and librosa took about 9 s of a 24-s match's 9.7 s: the
match path computes with numpy alone (the sentence model, the VQ-VAE decoder, the audio
features). These tests run the command in a fresh interpreter and read its imports.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

#: Modules a match must not import: the models' training stack and librosa's dependencies.
NOT_IMPORTED = (
    "torch",
    "transformers",
    "sentence_transformers",
    "librosa",
    "numba",
    "sklearn",
    "scipy.signal",
    "scipy.ndimage",
)


def imported_modules(args: list[str]) -> tuple[set[str], subprocess.CompletedProcess]:
    """Run ``qpg ARGS`` with ``-X importtime``; the modules it imported, and the run."""
    done = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "qpg_cli", *args],
        capture_output=True,
        text=True,
        check=False,
    )
    modules = {
        line.rsplit("|", 1)[1].strip()
        for line in done.stderr.splitlines()
        if line.startswith("import time:") and "|" in line
    }
    return modules, done


@pytest.fixture(scope="module")
def take(demo_corpus: Path) -> Path:
    (wav,) = sorted(demo_corpus.glob("*/*_0_1_1.wav"))
    return wav.with_suffix("")


@pytest.mark.parametrize("transcript", [True, False], ids=["with-textgrid", "audio-only"])
def test_qpg_match_imports_no_torch_sentence_transformers_or_librosa(
    demo_db, take, tmp_path, transcript
):
    out = tmp_path / "out.bvh"
    args = ["match", str(take.with_suffix(".wav"))]
    if transcript:
        args.append(str(take.with_suffix(".TextGrid")))
    modules, done = imported_modules([*args, "--db", str(demo_db), "-o", str(out)])
    assert done.returncode == 0, done.stdout + done.stderr[-2000:]
    assert out.stat().st_size > 0
    assert "numpy" in modules and "h5py" in modules  # the parsing of -X importtime works
    assert ("tokenizers" in modules) == transcript  # the sentence model only for text
    assert sorted(m for m in NOT_IMPORTED if m in modules) == []
