"""The method's claims, as statistical tests with fixed seeds on held-out demo takes.

Opt-in (``make claims``, or ``QPG_RUN_CLAIMS=1``): they build the default demo database (the
``cpu`` preset on ``qpg demo-corpus`` at its defaults, a few minutes; ``make claims`` reuses
``db/demo.h5``) and match 12 held-out takes of 40 s, each from 3 starting positions whose scores
are averaged (:func:`take_seeds`), so that the paired tests compare systems rather than starting
points. Every claim is a one-sided test at the 5 % level; run with ``-s`` to see the numbers.
Strokes are scored against the planted beats: the stressed onsets of the pitch-accented words,
which the audio reveals and the transcript does not (see :mod:`qpg_cli.demo_corpus`).

The claims: strokes land on accented syllables better than with random database segments, and
better with audio than with text alone; the planted "big" and "small" gestures appear at their
words more often with text; with audio tokens that mark the planted accents, audio beats text
alone (the search uses the input's audio). The numbers measured, the tokenizer-seed dependence
of the audio margin and the failed attempts with the k-means tokens are in docs/history.md §1.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binomtest, ttest_rel

from qpg_cli.audio import load_audio
from qpg_cli.bvh import BvhMotion, read_bvh, write_bvh
from qpg_cli.constants import HOP_LENGTH
from qpg_cli.database import open_database
from qpg_cli.decode import decode_motion, load_vqvae
from qpg_cli.demo_corpus import (
    SEMANTIC_GESTURES,
    SPEAKERS,
    TakePlan,
    plan_take,
    write_demo_corpus,
)
from qpg_cli.features import hand_speed, joint_positions, motion_features
from qpg_cli.match import load_search_tables, match_speech, speech_query
from qpg_cli.models.vqvae import GestureVQVAE, encode_sequence
from qpg_cli.models.weights import load_module
from qpg_cli.options import DEFAULT_DECODE, MatchOptions
from qpg_cli.search import search_codes
from qpg_cli.text import SentenceEmbedder
from qpg_cli.tokens.windows import audio_windows
from qpg_cli.transcript import read_transcript

HELD_OUT_TAKES = 12  # 8 minutes of held-out speech: enough for a paired comparison
HELD_OUT_SECONDS = 40.0
HELD_OUT_SEED = 11
ALPHA = 0.05  # one-sided significance level of every claim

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
    stems = write_demo_corpus(
        root, speakers=1, takes=HELD_OUT_TAKES, seconds=HELD_OUT_SECONDS, seed=HELD_OUT_SEED
    )
    return [Path(s) for s in stems]


def beat_onsets(stem: Path) -> np.ndarray:
    """Where the take's beats fall: the stressed onsets of its accented words (in the plan)."""
    take = int(stem.name.split("_")[3])
    plan = plan_take(SPEAKERS[0], take, seconds=HELD_OUT_SECONDS, seed=HELD_OUT_SEED)
    return plan.accented_onsets


def wrist_speed(path: Path) -> tuple[np.ndarray, float]:
    motion = read_bvh(path)
    return hand_speed(motion), motion.fps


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


def reconstructed(db_path: Path, bvh: Path) -> BvhMotion:
    """The ceiling: the take's own motion through the database's VQ-VAE and its decoder
    (``--decode vqvae``): what the codes alone give back."""
    with open_database(db_path) as db:
        # the encoder is the torch module (the numpy model that match loads only decodes)
        encoder = load_module(db.h5["models/vqvae"], GestureVQVAE)
        x = (motion_features(read_bvh(bvh)) - db.norm_mean) / db.norm_std
        codes = encode_sequence(encoder, x.astype(np.float32))
        return decode_motion(db, codes, duration=len(x) / 60, model=load_vqvae(db), mode="vqvae")


def random_segments(db_path: Path, duration: float, seed: int) -> BvhMotion:
    """The baseline: random database segments of 4 codes, decoded as ``qpg match`` decodes."""
    with open_database(db_path) as db:
        rng = np.random.default_rng(seed)
        n_codes = -(-round(duration * 60) // 8)
        starts = rng.choice(db.candidates, size=-(-n_codes // 4))
        codes = np.concatenate([db.codes[p : p + 4] for p in starts])[:n_codes]
        return decode_motion(db, codes, duration=duration, mode=DEFAULT_DECODE, positions=starts)


#: Initial positions per take (seeds i, i + 1000, ...), averaged: the paired tests then compare
#: systems rather than starting points.
SEEDS_PER_TAKE = 3


def take_seeds(i: int) -> range:
    return range(i, i + 1000 * SEEDS_PER_TAKE, 1000)


@pytest.fixture(scope="module")
def stroke_scores(claims_db, held_out, tmp_path_factory) -> dict[str, np.ndarray]:
    """Alignment of wrist-speed peaks with stressed-syllable onsets, per system and take
    (the mean over :func:`take_seeds` for the matched systems and random segments)."""
    from qpg_cli.match import Matcher

    tmp = tmp_path_factory.mktemp("strokes")
    systems = {
        "full": MatchOptions(),
        "no-audio": MatchOptions(use_audio=False),
        "no-text": MatchOptions(use_text=False),
    }
    scores: dict[str, list[float]] = {name: [] for name in (*systems, "random", "ceiling")}
    with Matcher(claims_db) as matcher:
        for i, stem in enumerate(held_out):
            wav, grid = stem.with_suffix(".wav"), stem.with_suffix(".TextGrid")
            onsets = beat_onsets(stem)
            duration = len(load_audio(wav)) / 16000
            per_seed: dict[str, list[float]] = {name: [] for name in (*systems, "random")}
            for seed in take_seeds(i):
                for system, options in systems.items():
                    out = tmp / f"{system}{i}.bvh"
                    matcher.match(wav, grid, out=out, options=options.replace(seed=seed))
                    per_seed[system].append(onset_alignment(*wrist_speed(out), onsets))
                out = tmp / f"random{i}.bvh"
                write_bvh(out, random_segments(claims_db, duration, seed=seed))
                per_seed["random"].append(onset_alignment(*wrist_speed(out), onsets))
            for name, values in per_seed.items():
                scores[name].append(float(np.mean(values)))
            out = tmp / f"reconstructed{i}.bvh"
            write_bvh(out, reconstructed(claims_db, stem.with_suffix(".bvh")))
            scores["ceiling"].append(onset_alignment(*wrist_speed(out), onsets))
    return {k: np.asarray(v) for k, v in scores.items()}


def paired(a: np.ndarray, b: np.ndarray) -> tuple[float, str]:
    """One-sided paired t-test that ``a`` is greater than ``b``: its p-value and a summary."""
    d = np.asarray(a) - np.asarray(b)
    p = float(ttest_rel(a, b, alternative="greater").pvalue)
    se = d.std(ddof=1) / np.sqrt(len(d))
    wins = int((d > 0).sum())
    return p, (
        f"{np.mean(a):.3f} vs {np.mean(b):.3f}: {d.mean():+.3f} ± {se:.3f} (se), "
        f"ahead in {wins}/{len(d)}, one-sided p = {p:.3g}"
    )


def test_gesture_strokes_follow_stressed_syllables_better_than_random_segments(stroke_scores):
    p, summary = paired(stroke_scores["full"], stroke_scores["random"])
    print("full vs random:", summary)
    print(f"the take's own codes decoded (the ceiling): {stroke_scores['ceiling'].mean():.3f}")
    assert p < ALPHA, summary


def test_gesture_strokes_follow_stressed_syllables_better_with_audio(stroke_scores):
    p, summary = paired(stroke_scores["full"], stroke_scores["no-audio"])
    print("full vs no-audio:", summary)
    print(f"audio only (--no-text): {stroke_scores['no-text'].mean():.3f}")
    assert p < ALPHA, summary


PLANTED_ENTRIES = 3  # pause, word, accented word's stressed syllable
PLANTED_SYSTEMS = {
    "full": MatchOptions(),
    "no-audio": MatchOptions(use_audio=False),
    "no-text": MatchOptions(use_text=False),
}


def planted_tokens(plan: TakePlan, n_tokens: int) -> np.ndarray:
    """Tokens that hear exactly what the demo corpus plants, shape (n_tokens, 2).

    Group 0 is constant; group 1 is 0 in pauses, 1 during words and 2 during the stressed
    syllable of an accented word. No tokenizer can do this from audio alone: it isolates what the
    search does with audio codes that carry the accents.
    """
    t = np.arange(n_tokens) * HOP_LENGTH / 16000
    label = np.zeros(n_tokens, dtype=np.int32)
    for w in plan.words:
        label[(t >= w.start) & (t < w.end)] = 1
    for w in plan.words:
        if w.accented:
            label[(t >= w.stress_onset) & (t < w.stress_end)] = 2
    return np.stack([np.zeros_like(label), label], axis=1)


class PlantedTokenizer:
    """The query side of :func:`planted_tokens` (``speech_query`` calls ``tokenize(wav)``)."""

    entries = PLANTED_ENTRIES

    def __init__(self, plan: TakePlan) -> None:
        self.plan = plan

    def tokenize(self, wav: np.ndarray) -> np.ndarray:
        return planted_tokens(self.plan, len(wav) // HOP_LENGTH)


@pytest.fixture(scope="module")
def planted_audio_scores(claims_db, held_out, tmp_path_factory) -> dict[str, np.ndarray]:
    """Stroke alignment when database and query audio windows come from planted tokens.

    The search, text, phase and decoder are the database's own; only the audio windows are
    replaced, on both sides (the database's training takes are re-planned from their stems).
    """
    tmp = tmp_path_factory.mktemp("planted")
    scores: dict[str, list[float]] = {name: [] for name in PLANTED_SYSTEMS}
    embedder = SentenceEmbedder()
    with open_database(claims_db) as db:
        windows = np.array(db.audio_windows)
        for take in db.takes:
            if take.db_start < 0:
                continue
            speaker, _, _, number, _ = take.stem.split("_")
            plan = plan_take(int(speaker), int(number), seconds=60.0, seed=0)
            tokens = planted_tokens(plan, plan.num_samples // HOP_LENGTH)
            rows = slice(take.db_start, take.db_start + take.n_codes)
            windows[rows] = audio_windows(tokens, n_codes=take.n_codes, entries=PLANTED_ENTRIES)
        tables = replace(load_search_tables(db), audio_windows=windows)
        model = load_vqvae(db)
        for i, stem in enumerate(held_out):
            take = int(stem.name.split("_")[3])
            plan = plan_take(SPEAKERS[0], take, seconds=HELD_OUT_SECONDS, seed=HELD_OUT_SEED)
            wav = load_audio(stem.with_suffix(".wav"))
            words = read_transcript(stem.with_suffix(".TextGrid"))
            query = speech_query(
                db, wav, words, embedder=embedder, tokenizer=PlantedTokenizer(plan)
            )
            duration = len(wav) / 16000
            for system, system_options in PLANTED_SYSTEMS.items():
                per_seed = []
                for seed in take_seeds(i):
                    options = system_options.replace(seed=seed)
                    result = search_codes(tables, query, options=options)
                    out = tmp / f"{system}{i}.bvh"
                    motion = decode_motion(
                        db,
                        result.codes,
                        duration=duration,
                        model=model,
                        mode=options.decode,
                        positions=np.array([st.position for st in result.steps]),
                    )
                    write_bvh(out, motion)
                    per_seed.append(onset_alignment(*wrist_speed(out), beat_onsets(stem)))
                scores[system].append(float(np.mean(per_seed)))
    return {k: np.asarray(v) for k, v in scores.items()}


def test_gesture_strokes_follow_accents_with_audio_tokens_that_carry_them(planted_audio_scores):
    """The search uses the input's own audio: with accent-bearing tokens, audio beats text alone.

    This is the claim of the test above with the tokenizer taken out of the question; it fails
    if the audio branch is ignored, as the reference's "own audio" path did (docs/method.md §6.7).
    """
    p, summary = paired(planted_audio_scores["full"], planted_audio_scores["no-audio"])
    print("planted audio tokens, full vs no-audio:", summary)
    print(f"planted audio tokens, audio only: {planted_audio_scores['no-text'].mean():.3f}")
    assert p < ALPHA, summary


# Detectors of the planted two-handed gestures (see demo_corpus.SEMANTIC_GESTURES), on the
# distance between the wrists (cm) during the word: "big" spreads them about a metre apart,
# "small" brings them together. The thresholds sit between the gesture and the resting
# distance of about 50 cm.
GESTURE_DETECTORS = {
    "big": lambda apart: apart.max() >= 80.0,
    "small": lambda apart: apart.min() <= 15.0,
}


def test_semantic_gestures_appear_at_their_words_with_text(claims_db, held_out, tmp_path):
    """The planted gestures appear at their words more often with text than with --no-text.

    Each occurrence of "big" or "small" is scored with and without text (the same word, seed and
    audio), and the discordant pairs go to an exact one-sided sign test (McNemar's test).
    """
    assert set(GESTURE_DETECTORS) <= set(SEMANTIC_GESTURES)
    seen = {"text": [], "no-text": []}
    for i, stem in enumerate(held_out):
        wav, grid = stem.with_suffix(".wav"), stem.with_suffix(".TextGrid")
        words = [w for w in read_transcript(grid).words if w.text in GESTURE_DETECTORS]
        for system, options in (
            ("text", MatchOptions()),
            ("no-text", MatchOptions(use_text=False)),
        ):
            out = tmp_path / f"{system}{i}.bvh"
            match_speech(wav, grid, out=out, db=claims_db, options=options.replace(seed=i))
            pos = joint_positions(read_bvh(out), joints=("RightHand", "LeftHand"))
            apart = np.linalg.norm(pos[:, 0] - pos[:, 1], axis=-1)
            for w in words:
                frames = slice(int(w.start * 60), max(int(w.end * 60), int(w.start * 60) + 1))
                seen[system].append(bool(GESTURE_DETECTORS[w.text](apart[frames])))
    text, plain = np.array(seen["text"]), np.array(seen["no-text"])
    assert len(text) >= 10
    only_text, only_plain = int((text & ~plain).sum()), int((plain & ~text).sum())
    p = binomtest(only_text, only_text + only_plain, 0.5, alternative="greater").pvalue
    summary = (
        f"gesture at {text.sum()}/{len(text)} words with text, {plain.sum()}/{len(plain)} "
        f"without; {only_text} only with text, {only_plain} only without, one-sided p = {p:.3g}"
    )
    print("semantic gestures:", summary)
    assert p < ALPHA, summary
