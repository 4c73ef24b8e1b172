"""The method's claims, as statistical tests with fixed seeds on held-out demo takes.

Opt-in (``make claims``, or ``QPG_RUN_CLAIMS=1``): they build the default demo database (the
``cpu`` preset on ``qpg demo-corpus`` at its defaults, a few minutes; ``make claims`` reuses
``db/demo.h5``) and match 12 held-out takes of 40 s. Run with ``-s`` to see the paired numbers.

One claim does not hold and is marked as an expected failure: with audio, strokes do not land on
stressed syllables measurably better than with text alone. Measured (pooled tokens, 12 takes):
0.447 against 0.454, a paired difference of −0.007 ± 0.019 (standard error), although full
matching is ahead on 9 of the 12 takes; against random database segments (0.302) the difference
is +0.146 ± 0.016, ahead on all 12. The audio term is one rank among the pose and frequency
ranks, and the learnt tokens of a 16-minute corpus seldom match closely (best window distances
of 7-10 of 11), so on this corpus it moves stroke timing by less than the take-to-take spread.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from qpg_cli.audio import load_audio
from qpg_cli.bvh import read_bvh, write_bvh
from qpg_cli.database import open_database
from qpg_cli.decode import decode_motion
from qpg_cli.demo_corpus import SEMANTIC_GESTURES, stressed_onsets, write_demo_corpus
from qpg_cli.features import joint_positions
from qpg_cli.match import match_speech
from qpg_cli.transcript import read_transcript

HELD_OUT_TAKES = 12  # 8 minutes of held-out speech: enough for a paired comparison

pytestmark = pytest.mark.skipif(
    not os.environ.get("QPG_RUN_CLAIMS"), reason="statistical claims: run with make claims"
)


@pytest.fixture(scope="module")
def claims_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The database `make demo` builds: default demo corpus, default preset.

    ``QPG_CLAIMS_DB`` names one already built that way (``make claims`` passes ``db/demo.h5``).
    """
    from qpg_cli.build import build_database

    if os.environ.get("QPG_CLAIMS_DB"):
        return Path(os.environ["QPG_CLAIMS_DB"])
    root = tmp_path_factory.mktemp("claims")
    write_demo_corpus(root / "demo", seed=0)
    return build_database(root / "demo", out=root / "demo.h5", progress=False).path


@pytest.fixture(scope="module")
def held_out(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Demo takes the database never saw (another corpus seed, same speaker)."""
    root = tmp_path_factory.mktemp("held_out")
    stems = write_demo_corpus(root, speakers=1, takes=HELD_OUT_TAKES, seconds=40.0, seed=11)
    return [Path(s) for s in stems]


def wrist_speed(path: Path) -> tuple[np.ndarray, float]:
    motion = read_bvh(path)
    pos = joint_positions(motion, joints=("RightHand", "LeftHand"))
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=-1).max(axis=1) * motion.fps
    return speed, motion.fps


def onset_alignment(speed: np.ndarray, fps: float, onsets: np.ndarray, *, sigma=0.08) -> float:
    """Mean over stressed onsets of exp(-d²/2σ²), d = distance to the nearest wrist-speed peak.

    Peaks are local maxima above the clip's 75th speed percentile; the first and last half second
    (decoder edges) are left out, and so are onsets there.
    """
    edge = int(0.5 * fps)
    inner = speed[1:-1]
    is_peak = (inner > speed[:-2]) & (inner >= speed[2:]) & (inner > np.percentile(speed, 75))
    peaks = np.flatnonzero(is_peak) + 1
    peaks = peaks[(peaks > edge) & (peaks < len(speed) - edge)]
    onsets = onsets[(onsets > 0.5) & (onsets < len(speed) / fps - 0.5)]
    if len(peaks) == 0 or len(onsets) == 0:
        return 0.0
    d = np.abs(onsets[:, None] - peaks[None, :] / fps).min(axis=1)
    return float(np.exp(-(d**2) / (2 * sigma**2)).mean())


def random_segments(db_path: Path, duration: float, seed: int) -> Path:
    """The baseline: random database segments of 4 codes, decoded the same way."""
    with open_database(db_path) as db:
        rng = np.random.default_rng(seed)
        n_codes = -(-round(duration * 60) // 8)
        starts = rng.choice(db.candidates, size=-(-n_codes // 4))
        codes = np.concatenate([db.codes[p : p + 4] for p in starts])[:n_codes]
        return decode_motion(db, codes, duration=duration)


@pytest.fixture(scope="module")
def stroke_scores(claims_db, held_out, tmp_path_factory) -> dict[str, float]:
    """Mean alignment of wrist-speed peaks with stressed-syllable onsets, per system."""
    tmp = tmp_path_factory.mktemp("strokes")
    scores: dict[str, list[float]] = {"full": [], "no-audio": [], "random": []}
    for i, stem in enumerate(held_out):
        wav, grid = stem.with_suffix(".wav"), stem.with_suffix(".TextGrid")
        onsets = stressed_onsets(read_transcript(grid))
        for system, kw in (("full", {}), ("no-audio", {"use_audio": False})):
            out = tmp / f"{system}{i}.bvh"
            match_speech(wav, grid, out=out, db=claims_db, seed=i, **kw)
            scores[system].append(onset_alignment(*wrist_speed(out), onsets))
        duration = len(load_audio(wav)) / 16000
        out = tmp / f"random{i}.bvh"
        write_bvh(out, random_segments(claims_db, duration, seed=i))
        scores["random"].append(onset_alignment(*wrist_speed(out), onsets))
    return {k: np.asarray(v) for k, v in scores.items()}


def paired(a: np.ndarray, b: np.ndarray) -> str:
    d = a - b
    se = d.std(ddof=1) / np.sqrt(len(d))
    wins = int((d > 0).sum())
    return f"{a.mean():.3f} vs {b.mean():.3f}: {d.mean():+.3f} ± {se:.3f} (se), {wins}/{len(d)}"


def test_gesture_strokes_follow_stressed_syllables_better_than_random_segments(stroke_scores):
    print("full vs random", paired(stroke_scores["full"], stroke_scores["random"]))
    print("full vs no-audio", paired(stroke_scores["full"], stroke_scores["no-audio"]))
    assert stroke_scores["full"].mean() > stroke_scores["random"].mean(), stroke_scores


@pytest.mark.xfail(
    strict=True, reason="audio's effect on stroke timing is within noise: see the module docstring"
)
def test_gesture_strokes_follow_stressed_syllables_better_with_audio(stroke_scores):
    assert stroke_scores["full"].mean() > stroke_scores["no-audio"].mean(), stroke_scores


def test_semantic_gestures_appear_at_their_words_with_text(claims_db, held_out, tmp_path):
    """'big' spreads the arms: wrists are further apart during 'big' with text than without."""
    assert "big" in SEMANTIC_GESTURES
    spread = {"text": [], "no-text": []}
    for i, stem in enumerate(held_out):
        wav, grid = stem.with_suffix(".wav"), stem.with_suffix(".TextGrid")
        bigs = [w for w in read_transcript(grid).words if w.text == "big"]
        for system, kw in (("text", {}), ("no-text", {"use_text": False})):
            out = tmp_path / f"{system}{i}.bvh"
            match_speech(wav, grid, out=out, db=claims_db, seed=i, **kw)
            motion = read_bvh(out)
            pos = joint_positions(motion, joints=("RightHand", "LeftHand"))
            apart = np.linalg.norm(pos[:, 0] - pos[:, 1], axis=-1)
            for w in bigs:
                frames = slice(int(w.start * 60), max(int(w.end * 60), int(w.start * 60) + 1))
                spread[system].append(float(apart[frames].max()))
    assert len(spread["text"]) >= 3
    print(
        f"wrist spread at 'big' over {len(spread['text'])} words: "
        f"{np.mean(spread['text']):.1f} cm with text, {np.mean(spread['no-text']):.1f} without"
    )
    assert np.mean(spread["text"]) > np.mean(spread["no-text"]), spread
