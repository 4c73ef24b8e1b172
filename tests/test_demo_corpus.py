"""The BEAT skeleton table and the synthetic demo corpus: layout, formats, planted relations."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import librosa
import numpy as np
import pytest
import soundfile as sf

from qpg_cli import demo_corpus as dc
from qpg_cli.beat_skeleton import NUM_CHANNELS, NUM_END_SITES, NUM_JOINTS, beat_skeleton
from qpg_cli.bvh import read_bvh
from qpg_cli.errors import CorpusError
from qpg_cli.kinematics import forward_kinematics
from qpg_cli.rotations import euler_to_matrix
from qpg_cli.transcript import read_transcript

BEAT_NAME = re.compile(r"^(\d+)_([a-z]+)_(\d+)_(\d+)_(\d+)$")
SECONDS = 8.0
TAKES = 3


def positions(values: np.ndarray, skeleton) -> np.ndarray:
    """World joint positions (T, J, 3) of BVH rows (T, 228) with XYZ channels."""
    n = values.shape[0]
    rotations = euler_to_matrix(values[:, 3:].reshape(n, -1, 3), "XYZ")
    return forward_kinematics(
        parents=skeleton.parents,
        offsets=skeleton.offsets,
        rotations=rotations,
        root_positions=values[:, :3],
    )


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> tuple[Path, list[Path], list[Path]]:
    root = tmp_path_factory.mktemp("demo")
    seen: list[Path] = []
    stems = dc.write_demo_corpus(
        root, speakers=1, takes=TAKES, seconds=SECONDS, seed=0, progress=seen.append
    )
    return root, stems, seen


# ---------------------------------------------------------------------------------------------
# skeleton


def test_beat_skeleton_matches_the_real_beat_header(samples):
    real = read_bvh(samples / "beat" / "2_scott_0_1_1.bvh_rot_vis.bvh").skeleton
    ours = beat_skeleton()
    assert ours.names == real.names
    assert np.array_equal(ours.parents, real.parents)
    assert [j.channels for j in ours.joints] == [j.channels for j in real.joints]
    np.testing.assert_allclose(ours.offsets, real.offsets, atol=1e-6)
    for a, b in zip(ours.joints, real.joints, strict=True):
        assert (a.end_site is None) == (b.end_site is None), a.name
        if a.end_site is not None:
            np.testing.assert_allclose(a.end_site, b.end_site, atol=1e-6)


def test_beat_skeleton_counts_and_scale():
    skel = beat_skeleton()
    assert len(skel.joints) == NUM_JOINTS == 75
    assert sum(j.end_site is not None for j in skel.joints) == NUM_END_SITES == 13
    assert skel.num_channels == NUM_CHANNELS == 228
    assert skel.joints[0].channels[:3] == ("Xposition", "Yposition", "Zposition")
    assert all(j.rotation_order == "XYZ" for j in skel.joints)
    big = beat_skeleton(scale=1.1)
    np.testing.assert_allclose(big.offsets, 1.1 * skel.offsets)
    assert big.same_topology(skel)
    with pytest.raises(ValueError):
        beat_skeleton(scale=0.0)


# ---------------------------------------------------------------------------------------------
# take numbers


def test_take_numbers_follow_the_official_split():
    assert dc.demo_takes(10) == [
        (1, "test"),
        *[(t, "train") for t in range(9, 17)],
        (57, "val"),
    ]
    assert [s for _, s in dc.demo_takes(3)] == ["test", "train", "val"]
    assert [s for _, s in dc.demo_takes(1)] == ["train"]
    takes = dc.demo_takes(40)
    counts = {s: sum(1 for _, x in takes if x == s) for s in ("train", "val", "test")}
    assert counts == {"train": 32, "val": 4, "test": 4}
    assert len({t for t, _ in takes}) == 40
    # Emotion-block takes of the official rule: 65 is test, 72 is val, 66 train.
    split = dict(dc.demo_takes(110))
    assert split[65] == "test" and split[72] == "val" and split[66] == "train"
    for bad in (0, 111):
        with pytest.raises(CorpusError):
            dc.demo_takes(bad)


# ---------------------------------------------------------------------------------------------
# files


def test_layout_and_names_are_beat_v02(corpus):
    root, stems, seen = corpus
    assert seen == stems
    assert len(stems) == TAKES
    for stem in stems:
        m = BEAT_NAME.match(stem.name)
        assert m, stem.name
        spk, name, kind, start, end = m.groups()
        assert stem.parent == root / spk
        assert (int(spk), name) == (1, "alba")
        assert kind == "0" and start == end
        for ext in (".bvh", ".wav", ".TextGrid"):
            assert stem.with_suffix(ext).is_file()
    assert sorted(p.name for p in (root / "1").iterdir()) == sorted(
        f"{s.name}{ext}" for s in stems for ext in (".bvh", ".wav", ".TextGrid")
    )


def test_bvh_wav_textgrid_agree(corpus):
    _, stems, _ = corpus
    for stem in stems:
        motion = read_bvh(stem.with_suffix(".bvh"))
        assert motion.skeleton.same_topology(beat_skeleton())
        np.testing.assert_allclose(
            motion.skeleton.offsets, beat_skeleton(scale=dc.SPEAKERS[0].scale).offsets, atol=1e-6
        )
        assert motion.frame_time_text == "0.008333"
        assert abs(motion.num_frames - SECONDS * 120) <= 1
        assert np.abs(motion.values[:, :3]).max() < 3.0  # Hips translation about 0
        legs = [
            c
            for n in motion.skeleton.names
            if "Leg" in n or "Foot" in n or "Toe" in n
            for c in motion.skeleton.channel_columns(n)
        ]
        assert np.all(motion.values[:, legs] == 0.0)
        fingers = motion.skeleton.channel_columns("RightHandIndex2")
        assert np.ptp(motion.values[:, fingers], axis=0).max() > 1.0  # the fingers move
        tips = [
            c
            for n in motion.skeleton.names
            if n.endswith("4")
            for c in motion.skeleton.channel_columns(n)
        ]
        assert len(tips) == 30 and np.all(motion.values[:, tips] == 0.0)  # they carry End Sites

        info = sf.info(stem.with_suffix(".wav"))
        assert (info.samplerate, info.channels, info.subtype) == (16000, 1, "PCM_16")
        assert abs(info.frames / 16000 - motion.num_frames / 120) <= 1 / 120

        words = read_transcript(stem.with_suffix(".TextGrid")).words
        assert len(words) >= 5
        assert all(0.0 <= w.start < w.end <= info.frames / 16000 for w in words)
        assert all(w.text in dc.VOCABULARY for w in words)
        gaps = [b.start - a.end for a, b in itertools.pairwise(words)]
        assert any(0.3 - 1e-6 <= g <= 1.2 + 1e-6 for g in gaps)  # pauses between phrases


def test_same_arguments_give_identical_files_other_seeds_differ(corpus, tmp_path):
    _, stems, _ = corpus
    again = dc.write_demo_corpus(tmp_path / "a", speakers=1, takes=TAKES, seconds=SECONDS, seed=0)
    other = dc.write_demo_corpus(tmp_path / "b", speakers=1, takes=TAKES, seconds=SECONDS, seed=1)
    for s0, s1, s2 in zip(stems, again, other, strict=True):
        for ext in (".bvh", ".wav", ".TextGrid"):
            first = s0.with_suffix(ext).read_bytes()
            assert first == s1.with_suffix(ext).read_bytes()
            assert first != s2.with_suffix(ext).read_bytes()
    # Takes of one corpus are not copies of each other either.
    texts = {s.with_suffix(".TextGrid").read_text() for s in stems}
    assert len(texts) == len(stems)


def test_bad_arguments_raise_corpus_errors(tmp_path):
    (tmp_path / "file").write_text("x")
    for kwargs in ({"speakers": 0}, {"speakers": 11}, {"takes": 0}, {"seconds": 1.0}):
        with pytest.raises(CorpusError):
            dc.write_demo_corpus(tmp_path / "c", **kwargs)
    with pytest.raises(CorpusError):
        dc.write_demo_corpus(tmp_path / "file", takes=1, seconds=4.0)
    assert not (tmp_path / "c").exists()


# ---------------------------------------------------------------------------------------------
# planted relations


def test_rest_pose_hangs_the_arms_beside_the_hips(corpus):
    _, stems, _ = corpus
    for stem in stems:
        motion = read_bvh(stem.with_suffix(".bvh"))
        skel = motion.skeleton
        pos = positions(motion.values[:1].astype(np.float64), skel)[0]
        hips = pos[skel.index("Hips")]
        for side in ("Right", "Left"):
            shoulder = pos[skel.index(side + "Arm")]
            wrist = pos[skel.index(side + "Hand")]
            assert wrist[1] < shoulder[1] - 35.0  # well below the shoulder
            assert abs(wrist[1] - hips[1]) < 12.0  # at hip height
            assert 12.0 < abs(wrist[0] - hips[0]) < 35.0  # beside the hips
            assert np.sign(wrist[0]) == (-1 if side == "Right" else 1)
            assert abs(wrist[2] - hips[2]) < 15.0  # not held in front


def _peak_speed(speed: np.ndarray, times: np.ndarray) -> list[float]:
    """The highest speed within ±50 ms of each time."""
    frames = np.round(times * 120).astype(int)
    return [float(speed[max(f - 6, 0) : f + 7].max()) for f in frames]


def _plan_of(stem: Path) -> dc.TakePlan:
    speaker, _, _, take, _ = BEAT_NAME.match(stem.name).groups()
    return dc.plan_take(int(speaker), int(take), seconds=SECONDS, seed=0)


def test_wrist_speed_peaks_at_accented_onsets(corpus, rng):
    _, stems, _ = corpus
    at_accents, at_plain, at_random = [], [], []
    for stem in stems:
        motion = read_bvh(stem.with_suffix(".bvh"))
        skel = motion.skeleton
        hand = dc.SPEAKERS[0].hand.capitalize() + "Hand"
        wrist = positions(motion.values.astype(np.float64), skel)[:, skel.index(hand)]
        speed = np.r_[0.0, np.linalg.norm(np.diff(wrist, axis=0), axis=1) * 120]
        plan = _plan_of(stem)
        accented = plan.accented_onsets
        assert accented.size >= 2
        # the transcript gives every stressed onset; the accented ones are among them
        every = dc.stressed_onsets(read_transcript(stem.with_suffix(".TextGrid")))
        assert np.abs(every[:, None] - accented[None, :]).min(axis=0).max() < 1e-6
        plain = [w.stress_onset for w in plan.words if w.content and not w.accented]

        at_accents += _peak_speed(speed, accented)
        at_plain += _peak_speed(speed, np.asarray(plain))
        at_random += _peak_speed(speed, rng.uniform(0.5, SECONDS - 0.5, 200))
    assert len(at_plain) >= 3
    assert np.median(at_accents) > 2.0 * np.median(at_random)
    assert np.median(at_accents) > 1.5 * np.median(at_plain)


def test_plan_strokes_lie_within_40_ms_of_accented_onsets():
    plan = dc.plan_take(2, 9, seconds=30.0, seed=3)
    onsets = plan.accented_onsets
    strokes = np.array([s.time for s in plan.strokes])
    assert strokes.size >= 10
    assert np.abs(strokes[:, None] - onsets[None, :]).min(axis=1).max() <= 0.04 + 1e-9
    beaten = {s.word for s in plan.strokes}
    assert all(plan.words[i].accented for i in beaten)
    # Tempo-free: the onset is the same fraction of the word for every speaker.
    assert dc.stress_fraction("big") == 0.0
    assert 0.1 < dc.stress_fraction("important") < 0.4  # im-POR-tant
    slow = dc.word_duration("important", tempo=0.9)
    fast = dc.word_duration("important", tempo=1.1)
    assert slow > fast


def test_accents_fall_on_content_words_at_their_rate():
    words = [w for take in range(9, 19) for w in dc.plan_take(1, take, seconds=60.0).words]
    assert not any(w.accented for w in words if not w.content)
    assert all(w.accented for w in words if w.text in dc.SEMANTIC_GESTURES)
    free = [w.accented for w in words if w.content and w.text not in dc.SEMANTIC_GESTURES]
    assert len(free) > 200
    assert abs(np.mean(free) - dc.ACCENT_RATE) < 0.06
    # the same word is accented in some places and not in others
    by_word: dict[str, set[bool]] = {}
    for w in words:
        if w.content and w.text not in dc.SEMANTIC_GESTURES:
            by_word.setdefault(w.text, set()).add(w.accented)
    assert sum(len(v) == 2 for v in by_word.values()) >= 10


def _plan_with(word: str, speaker: int) -> dc.TakePlan:
    for take in range(9, 30):
        plan = dc.plan_take(speaker, take, seconds=20.0)
        if any(s.kind == word for s in plan.strokes):
            return plan
    raise AssertionError(f"no demo take of speaker {speaker} says {word!r}")


@pytest.mark.parametrize("speaker", [1, 3])  # right- and left-handed
def test_semantic_words_come_with_their_gestures(speaker):
    for word in ("big", "small", "me", "up", "you"):
        plan = _plan_with(word, speaker)
        skel = dc.demo_skeleton(speaker)
        pos = positions(dc.synthesize_motion(plan), skel)
        side = plan.speaker.hand.capitalize()
        right, left = pos[:, skel.index("RightHand")], pos[:, skel.index("LeftHand")]
        wrist = pos[:, skel.index(side + "Hand")]
        spread = np.linalg.norm(right - left, axis=1)
        for s in (s for s in plan.strokes if s.kind == word):
            w = plan.words[s.word]
            f = round((w.start + w.end) / 2 * 120)
            if word == "big":
                assert spread[f] > 85.0 and spread[f] > np.median(spread) + 30.0
            elif word == "small":
                assert spread[f] < 15.0 and min(right[f, 2], left[f, 2]) > 15.0
            elif word == "me":
                chest = pos[f, skel.index("Spine3")]
                assert abs(wrist[f, 0] - chest[0]) < 10.0  # at the body's midline
                assert abs(wrist[f, 1] - chest[1]) < 15.0  # at chest height
                assert 0.0 < wrist[f, 2] - chest[2] < 30.0  # on the front of the chest
            elif word == "up":
                assert wrist[f, 1] > pos[f, skel.index("HeadEnd"), 1]
            else:  # "you": the arm points forward at about shoulder height
                shoulder = pos[f, skel.index(side + "Arm")]
                assert wrist[f, 2] - shoulder[2] > 35.0
                assert abs(wrist[f, 1] - shoulder[1]) < 15.0


def test_no_shakes_the_head():
    plan = next(
        p for take in range(9, 40) if (p := dc.plan_take(4, take, seconds=20.0)).head_shakes
    )
    values = dc.synthesize_motion(plan)
    yaw = values[:, dc.demo_skeleton(4).rotation_columns("Neck1")[1]]
    onset, end = plan.head_shakes[0]
    during = yaw[round(onset * 120) : round(end * 120)]
    assert np.ptp(during) > 15.0
    assert np.ptp(yaw[:60]) < 10.0  # the lead-in is calm


# ---------------------------------------------------------------------------------------------
# hands, fingers and shoulders

FINGERS = ("Index", "Middle", "Ring", "Pinky")
#: A real BEAT take (2_scott_0_1_1 at 15 fps, docs/history.md §5): per joint group, the median
#: over its joints (both sides) of the largest Euler channel's std (deg), and the median angular
#: speed (largest channel change per frame x 15, deg/s).
REAL_BEAT = {
    "upper arms": (("Arm",), 17.8, 50.0),
    "wrists": (("Hand",), 9.8, 26.0),
    "finger bases": (("HandIndex1", "HandMiddle1", "HandRing1", "HandPinky1"), 5.4, 11.0),
    "finger middles and tips": (
        tuple(f"Hand{f}{k}" for f in FINGERS for k in (2, 3)),
        4.9,
        6.0,
    ),
    "thumbs": (("HandThumb1", "HandThumb2", "HandThumb3"), 2.5, 5.0),
    "shoulders": (("Shoulder",), 2.5, 5.0),
}
HAND_SECONDS = 40.0


@pytest.fixture(scope="module")
def hand_takes() -> list[tuple[dc.TakePlan, np.ndarray]]:
    """Two takes each of a pinching right-handed, a fist-beating and a left-handed speaker."""
    plans = [dc.plan_take(s, t, seconds=HAND_SECONDS) for s in (1, 2, 3) for t in (9, 10)]
    return [(plan, dc.synthesize_motion(plan)) for plan in plans]


def _flexion(plan: dc.TakePlan, values: np.ndarray, joint: str) -> np.ndarray:
    """Flexion (Z, sign of the right hand) of a joint of the dominant hand, e.g. "Index1"."""
    side = plan.speaker.hand.capitalize()
    z = values[:, dc.demo_skeleton(plan.speaker).rotation_columns(f"{side}Hand{joint}")[2]]
    return z if side == "Right" else -z


def _hand_shape(plan: dc.TakePlan, values: np.ndarray) -> dict[str, np.ndarray]:
    """Per frame, measures of the dominant hand's shape (see the assertions that use them)."""
    skel = dc.demo_skeleton(plan.speaker)
    side = plan.speaker.hand.capitalize()
    others = sum(_flexion(plan, values, f + "1") for f in FINGERS[1:]) / 3.0
    # thumb and index tips in the wrist's frame (forward kinematics of the hand alone)
    names = [f"{side}Hand{j}" for j in ("", "Index", *(f"Index{k}" for k in range(1, 5)))]
    names += [f"{side}HandThumb{k}" for k in range(1, 5)]
    joints = [skel.index(name) for name in names]
    rotations = euler_to_matrix(
        np.stack([values[:, skel.rotation_columns(name)] for name in names], axis=1), "XYZ"
    )
    rotations[:, 0] = np.eye(3)
    pos = forward_kinematics(
        parents=np.array([-1] + [joints.index(skel.parents[j]) for j in joints[1:]]),
        offsets=skel.offsets[joints],
        rotations=rotations,
        root_positions=np.zeros((len(values), 3)),
    )
    tip = {f: pos[:, names.index(f"{side}Hand{f}4")] for f in ("Thumb", "Index")}
    y = {f: values[:, skel.rotation_columns(f"{side}Hand{f}1")[1]] for f in ("Index", "Pinky")}
    return {
        "pointing": others - _flexion(plan, values, "Index1"),  # index straight, others bent
        "curl": others,
        "pinch": np.linalg.norm(tip["Thumb"] - tip["Index"], axis=1),  # cm
        "spread": (y["Index"] - y["Pinky"]) * (1.0 if side == "Right" else -1.0),
    }


def _frames(plan: dc.TakePlan, kinds: tuple[str, ...]) -> np.ndarray:
    """The mid-word frames of the semantic gestures of ``kinds``, the stroke frames of beats."""
    out = []
    for s in plan.strokes:
        if s.kind in kinds:
            w = plan.words[s.word]
            out.append(s.time if s.kind == "beat" else (w.start + w.end) / 2)
    return np.round(np.array(out) * 120).astype(int)


def _elsewhere(plan: dc.TakePlan) -> np.ndarray:
    """Frames inside phrases and over 0.8 s from every semantic gesture."""
    t = np.arange(plan.num_frames) / 120
    inside = np.zeros(t.shape, bool)
    for a, b in plan.phrases:
        inside |= (t > a) & (t < b)
    for s in plan.strokes:
        if s.kind != "beat":
            inside &= np.abs(t - s.time) > 0.8
    return np.flatnonzero(inside)


def test_hands_fingers_and_shoulders_move_as_in_real_beat(hand_takes):
    stds: dict[str, list[float]] = {g: [] for g in REAL_BEAT}
    speeds: dict[str, list[np.ndarray]] = {g: [] for g in REAL_BEAT}
    for plan, values in hand_takes:
        skel = dc.demo_skeleton(plan.speaker)
        v = values[::8]  # 15 fps, as measured on the real take
        for group, (suffixes, _, _) in REAL_BEAT.items():
            for joint in (side + s for side in ("Right", "Left") for s in suffixes):
                c = v[:, skel.rotation_columns(joint)]
                stds[group].append(float(c.std(axis=0).max()))
                speeds[group].append(np.abs(np.diff(c, axis=0)).max(axis=1) * 15)
        # every joint of the hands that bends moves (only the tips, which carry End Sites, not)
        for joint in skel.names:
            if "Hand" in joint and not joint.endswith("4"):
                assert values[:, skel.rotation_columns(joint)].std(axis=0).max() > 0.5, joint
    for group, (_, real_std, real_speed) in REAL_BEAT.items():
        std, speed = np.median(stds[group]), np.median(np.concatenate(speeds[group]))
        assert real_std / 2 < std < 2 * real_std, (group, std)
        assert real_speed / 3 < speed < 3 * real_speed, (group, speed)
    # the arms do not rest still between strokes (the corpus without idle sway: 7 deg/s)
    assert np.median(np.concatenate(speeds["upper arms"])) > 20.0


def test_fingers_curl_together_the_tips_least(hand_takes):
    plan, values = hand_takes[0]
    for finger in FINGERS:
        base, middle, tip = (_flexion(plan, values, f"{finger}{k}") for k in (1, 2, 3))
        assert np.corrcoef(base, middle)[0, 1] > 0.95 and np.corrcoef(middle, tip)[0, 1] > 0.95
        assert base.std() > middle.std() > tip.std() > 1.0
    # one synergy per finger, not a single curl of the whole hand
    index, pinky = (_flexion(plan, values, f + "1") for f in ("Index", "Pinky"))
    assert np.corrcoef(index, pinky)[0, 1] < 0.9


@pytest.fixture(scope="module")
def hand_shapes(hand_takes) -> list[dict[str, np.ndarray]]:
    return [_hand_shape(plan, values) for plan, values in hand_takes]


def test_hand_shapes_belong_to_the_gesture(hand_takes, hand_shapes):
    for (plan, _), shape in zip(hand_takes, hand_shapes, strict=True):
        other = _elsewhere(plan)
        point, big, small = (_frames(plan, k) for k in (("you", "me", "up"), ("big",), ("small",)))
        assert point.size and other.size > 1000
        # an index finger points at "you", "me" and "up"
        assert shape["pointing"][point].min() > np.percentile(shape["pointing"][other], 95) + 10
        # open spread palms for "big": fingers straight and apart
        if big.size:
            curl, spread = shape["curl"][other], shape["spread"][other]
            assert np.median(shape["curl"][big]) < np.percentile(curl, 5)
            assert shape["curl"][big].max() < np.median(curl)
            assert shape["spread"][big].min() > np.percentile(spread, 95)
        # thumb and index pinched together for "small"
        if small.size:
            pinch = shape["pinch"][other]
            assert np.median(shape["pinch"][small]) < min(3.0, np.percentile(pinch, 5))
            assert shape["pinch"][small].max() < 4.0 < np.median(pinch)
    assert sum(_frames(p, ("big",)).size for p, _ in hand_takes) >= 3
    assert sum(_frames(p, ("small",)).size for p, _ in hand_takes) >= 3


def test_speakers_have_their_own_hand_style(hand_takes, hand_shapes):
    """Speaker 1 pinches on beats, speaker 2 makes a loose fist: each take says which."""
    at_beats = []
    for (plan, _), shape in zip(hand_takes[:4], hand_shapes[:4], strict=True):
        beats = _frames(plan, ("beat",))
        assert beats.size >= 10
        at_beats.append((np.median(shape["pinch"][beats]), np.median(shape["curl"][beats])))
    (p1, c1), (p1b, c1b), (p2, c2), (p2b, c2b) = at_beats
    assert {dc.demo_speaker(1).hands.beat, dc.demo_speaker(2).hands.beat} == {"pinch", "fist"}
    assert {s.hands.beat for s in dc.SPEAKERS} == set(dc.BEAT_HANDS)
    assert len({s.hands for s in dc.SPEAKERS}) == len(dc.SPEAKERS)
    assert max(p1, p1b) + 1.5 < min(p2, p2b)  # thumb and index closer (cm)
    assert max(c1, c1b) + 5.0 < min(c2, c2b)  # the other fingers more bent (deg)
    assert abs(p1 - p1b) < 1.0 and abs(c1 - c1b) < 3.0  # a style, the same in every take


def test_shoulders_lift_with_the_gestures(hand_takes):
    for plan, values in hand_takes:
        side = plan.speaker.hand.capitalize()
        z = values[:, dc.demo_skeleton(plan.speaker).rotation_columns(side + "Shoulder")[2]]
        lift = -z if side == "Right" else z
        up = _frames(plan, ("up",))
        assert np.median(lift[up]) > np.median(lift[_elsewhere(plan)]) + 3.0
        assert np.median(lift[_frames(plan, ("beat",))]) > np.median(lift) + 0.5


def _word_patterns(stem: Path) -> list[tuple[str, np.ndarray]]:
    """Per word: its log-mel spectrogram resampled to 12 frames, centred and unit-norm."""
    y, sr = sf.read(stem.with_suffix(".wav"), dtype="float32")
    mel = librosa.feature.melspectrogram(y=y, sr=sr, n_fft=512, hop_length=160, n_mels=40)
    logmel = librosa.power_to_db(mel, ref=1.0)
    out = []
    for w in read_transcript(stem.with_suffix(".TextGrid")).words:
        seg = logmel[:, int(w.start * 100) : int(w.end * 100)]
        x = np.stack(
            [
                np.interp(np.linspace(0, seg.shape[1] - 1, 12), np.arange(seg.shape[1]), r)
                for r in seg
            ]
        )
        v = (x - x.mean()).ravel()
        out.append((w.text, v / np.linalg.norm(v)))
    return out


def test_a_word_sounds_the_same_in_every_take(corpus):
    _, stems, _ = corpus
    a, b = _word_patterns(stems[0]), _word_patterns(stems[1]) + _word_patterns(stems[2])
    same = [u @ v for tu, u in a for tv, v in b if tu == tv]
    other = [u @ v for tu, u in a for tv, v in b if tu != tv]
    assert len(same) >= 5
    assert np.mean(same) > 0.85
    assert np.mean(same) > np.mean(other) + 0.25
    assert np.percentile(same, 10) > np.percentile(other, 90)


def test_the_stressed_syllable_is_louder():
    plan = dc.plan_take(2, 9, seconds=30.0)
    y = dc.synthesize_speech(plan).astype(np.float64)
    louder = []
    for w in plan.words:
        if len(dc.VOCABULARY[w.text].split(".")) < 2:
            continue
        t = np.arange(round(w.start * 16000), round(w.end * 16000))
        inside = (t >= w.stress_onset * 16000) & (t < w.stress_end * 16000)
        louder.append(np.sqrt(np.mean(y[t[inside]] ** 2)) > np.sqrt(np.mean(y[t[~inside]] ** 2)))
    assert len(louder) >= 5
    assert np.mean(louder) >= 0.8


def _stress_prosody(plan: dc.TakePlan) -> dict[tuple[str, bool], list[tuple[float, float]]]:
    """Per (word, accented): the stressed syllable's level (dB) and peak pitch (Hz) per use."""
    y = dc.synthesize_speech(plan).astype(np.float64)
    f0 = librosa.yin(y, fmin=60, fmax=400, sr=16000, frame_length=1024, hop_length=160)
    out: dict[tuple[str, bool], list[tuple[float, float]]] = {}
    for w in plan.words:
        if not w.content:
            continue
        a, b = round(w.stress_onset * 16000), round(w.stress_end * 16000)
        level = 10 * np.log10(np.mean(y[a:b] ** 2))
        pitch = float(np.median(f0[a // 160 : b // 160 + 1]))
        out.setdefault((w.text, w.accented), []).append((level, pitch))
    return out


def test_an_accented_stress_is_louder_and_higher_than_the_same_word_unaccented():
    # one speaker, one tempo: compare each word with itself
    table: dict[tuple[str, bool], list[tuple[float, float]]] = {}
    for take in (9, 10, 11):
        for key, values in _stress_prosody(dc.plan_take(1, take, seconds=60.0)).items():
            table.setdefault(key, []).extend(values)
    level_gain, pitch_gain = [], []
    for (word, accented), values in table.items():
        if accented and (word, False) in table:
            acc, plain = np.mean(values, axis=0), np.mean(table[(word, False)], axis=0)
            level_gain.append(acc[0] - plain[0])
            pitch_gain.append(acc[1] / plain[1])
    assert len(level_gain) >= 8
    assert 1.5 < np.median(level_gain) < 4.5  # +3 dB planted
    assert np.median(pitch_gain) > 1.03  # +16 % against +6 % at the vowel's centre
