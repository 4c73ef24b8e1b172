"""Building from a BEAT2 root (SMPL-X npz) and matching with that database: the demo corpus in
BEAT2's layout, the per-database joints (SMPL-X's 13), what the database keeps of the model
file, the errors, and the real sample as a one-take BEAT2 folder."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import soundfile as sf

from cli_helpers import assert_one_error_line, invoke
from qpg_cli.build import build_database
from qpg_cli.bvh import BvhMotion, read_bvh, write_bvh
from qpg_cli.corpus_beat2 import discover_beat2
from qpg_cli.database import open_database
from qpg_cli.demo_corpus import SPEAKERS, demo_skeleton, demo_takes, plan_take, synthesize_motion
from qpg_cli.demo_corpus.beat2 import beat2_motion, speaker_betas
from qpg_cli.errors import CorpusError, DatabaseError
from qpg_cli.features import hand_speed, mirror_features
from qpg_cli.layout import BEAT, BEAT2, SMPLX_UPPER_BODY_JOINTS, layout_of, mirror_name
from qpg_cli.match import Matcher
from qpg_cli.options import MatchOptions
from qpg_cli.smplx.beat2_npz import read_beat2_npz
from qpg_cli.smplx.convert import beat2_to_bvh, bvh_to_beat2
from qpg_cli.smplx.joints import JOINT_NAMES
from qpg_cli.smplx.model import load_smplx_model
from qpg_cli.smplx.skeleton import smplx_skeleton
from smplx_helpers import rest_joints, write_model

SECONDS = 20.0
STILL = ("pelvis", "jaw", "left_eye_smplhf", "right_eye_smplhf")


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic SMPL-X model file (the real one is licensed)."""
    return write_model(tmp_path_factory.mktemp("model") / "SMPLX_NEUTRAL_2020.npz")


@pytest.fixture(scope="module")
def beat2_demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo corpus in BEAT2's layout: one speaker, 4 takes of 20 s (2 train, 1 val, 1 test)."""
    root = tmp_path_factory.mktemp("beat2") / "beat_english_v2.0.0"
    result = invoke(
        "demo-corpus", root, "--layout", "beat2", "--speakers", 1, "--takes", 4,
        "--seconds", SECONDS,
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    return root


@pytest.fixture(scope="module")
def beat2_db(beat2_demo: Path, model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny database of :func:`beat2_demo`, built with the synthetic model."""
    out = tmp_path_factory.mktemp("db2") / "beat2.h5"
    result = invoke("build-db", beat2_demo, "-o", out, "--preset", "tiny", "--smplx-model", model)
    assert result.exit_code == 0, result.output
    return out


def _stems() -> list[tuple[str, str]]:
    speaker = SPEAKERS[0]
    return [
        (f"{speaker.id}_{speaker.name}_0_{take}_{take}", split) for take, split in demo_takes(4)
    ]


# the demo corpus as BEAT2 ----------------------------------------------------------------------


def test_demo_corpus_beat2_writes_the_dataset_layout(beat2_demo, tmp_path):
    stems = _stems()
    csv = (beat2_demo / "train_test_split.csv").read_text().splitlines()
    assert csv == ["id,type", *(f"{stem},{split}" for stem, split in stems)]
    betas = []
    for stem, _ in stems:
        take = read_beat2_npz(beat2_demo / "smplxflame_30" / f"{stem}.npz")  # validated
        assert take.poses.shape == (round(SECONDS * 30), 165)
        assert take.trans.shape == (round(SECONDS * 30), 3)
        betas.append(take.betas)
        assert (beat2_demo / "textgrid" / f"{stem}.TextGrid").is_file()
    # one body shape per speaker, as BEAT2's speakers have
    assert all(np.array_equal(b, betas[0]) for b in betas) and betas[0].shape == (300,)
    # the speech and the transcripts are the BEAT-layout corpus's, byte for byte
    beat = tmp_path / "beat"
    assert (
        invoke("demo-corpus", beat, "--speakers", 1, "--takes", 1, "--seconds", SECONDS).exit_code
        == 0
    )
    stem = stems[1][0]  # take 9, the one take of a one-take corpus
    for ext, folder in ((".wav", "wave16k"), (".TextGrid", "textgrid")):
        ours = (beat2_demo / folder / f"{stem}{ext}").read_bytes()
        assert ours == (beat / "1" / f"{stem}{ext}").read_bytes()


def test_demo_beat2_motion_carries_the_planted_strokes():
    # the SMPL-X wrists move when and as fast as the BEAT skeleton's: the beats stay on the
    # accents (hand speed is the stroke tokenizer's teacher)
    speaker = SPEAKERS[0]
    plan = plan_take(speaker, 9, seconds=SECONDS, seed=0)
    beat = BvhMotion(demo_skeleton(speaker), 1 / 120, synthesize_motion(plan).astype(np.float32))
    smplx = beat2_to_bvh(
        beat2_motion(plan, betas=speaker_betas(speaker, seed=0)), rest_joints=rest_joints()
    )
    ours = hand_speed(smplx, fps=60, joints=BEAT2.hands)
    theirs = hand_speed(beat, fps=60)
    n = min(len(ours), len(theirs))
    assert np.corrcoef(ours[:n], theirs[:n])[0, 1] > 0.95
    assert 0.8 < ours.mean() / theirs.mean() < 1.25


# layouts ---------------------------------------------------------------------------------------


def test_layouts_name_their_joints_and_mirror_them():
    assert set(SMPLX_UPPER_BODY_JOINTS) <= set(JOINT_NAMES)
    assert BEAT2.feature_dim == 117 and BEAT.feature_dim == 135
    assert (
        mirror_name("RightForeArm") == "LeftForeArm"
        and mirror_name("left_collar") == "right_collar"
    )
    assert mirror_name("spine3") == "spine3"
    # a database without layout keys is a BEAT one; BEAT adds none (its databases stay as they were)
    assert layout_of({}) == BEAT and BEAT.config() == {}
    assert layout_of(json.loads(json.dumps(BEAT2.config()))) == BEAT2
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 117)).astype(np.float32)
    mirrored = mirror_features(x, joints=BEAT2.upper_body)
    assert np.array_equal(mirror_features(mirrored, joints=BEAT2.upper_body), x)
    s = np.diag([-1.0, 1.0, 1.0])
    right, left = BEAT2.upper_body.index("right_wrist"), BEAT2.upper_body.index("left_wrist")
    expected = s @ x[0, 9 * left : 9 * left + 9].reshape(3, 3) @ s
    assert np.allclose(mirrored[0, 9 * right : 9 * right + 9].reshape(3, 3), expected)


# build and match -------------------------------------------------------------------------------


def test_beat2_database_keeps_the_layout_and_the_body_shapes(beat2_db, beat2_demo, model):
    stems = _stems()
    with open_database(beat2_db) as db:
        assert db.layout.name == "beat2" and db.upper_body_joints == SMPLX_UPPER_BODY_JOINTS
        assert db.config["flat_hand_mean"] is True and db.norm_mean.shape == (117,)
        assert [(t.stem, t.split) for t in db.takes] == sorted(
            stems, key=lambda s: ("train", "val", "test").index(s[1])
        )
        betas = read_beat2_npz(beat2_demo / "smplxflame_30" / f"{stems[1][0]}.npz").betas
        assert np.array_equal(db.speaker_betas(1), betas)
        rest = load_smplx_model(model).rest_joints(betas)
        assert np.array_equal(db.speaker_rest_joints(1), rest)
        # the output skeleton is SMPL-X's for that shape, at rest, with no model file
        skeleton = smplx_skeleton(rest)
        assert db.template.skeleton.same_topology(skeleton)
        assert np.allclose(db.template.skeleton.offsets, skeleton.offsets, atol=1e-6)
        assert not np.any(db.template.values)
        assert not set(STILL) & set(db.motion_joints)
        assert {"right_wrist", "left_index1"} <= set(db.motion_joints)


@pytest.mark.parametrize("decode", ["frames", "vqvae", "hybrid"])
def test_match_writes_bvh_on_the_smplx_skeleton(decode, beat2_db, beat2_demo, tmp_path):
    wav = beat2_demo / "wave16k" / f"{_stems()[0][0]}.wav"  # the test take
    out = tmp_path / "out.bvh"
    result = invoke("match", wav, "--db", beat2_db, "-o", out, "--decode", decode)
    assert result.exit_code == 0, result.output
    motion = read_bvh(out)
    with open_database(beat2_db) as db:
        assert motion.skeleton.same_topology(db.template.skeleton)
    assert motion.num_frames == round(SECONDS * 60)
    values = np.asarray(motion.values)
    root = motion.skeleton.channel_columns("root")
    pelvis = motion.skeleton.rotation_columns("pelvis")
    assert not np.any(values[:, root]) and not np.any(values[:, pelvis])  # hip-centric
    elbow = values[:, motion.skeleton.rotation_columns("right_elbow")]
    assert np.abs(elbow).max() > 5.0  # written, not at rest (the demo's elbows bend)
    if decode == "frames":  # the corpus's own frames: the arms move (the tiny VQ-VAE barely)
        assert np.ptp(elbow, axis=0).max() > 5.0


# matching into the dataset's npz (issue 25, "Writing") -----------------------------------------

#: The dataset's seven keys, in its order, with its dtypes and shapes (T: frames), as the real
#: take 2_scott_0_1_1.npz has them.
DATASET_LAYOUT = [
    ("betas", "<f4", (300,)),
    ("poses", "<f4", ("T", 165)),
    ("expressions", "<f8", ("T", 100)),
    ("trans", "<f8", ("T", 3)),
    ("model", "<U9", ()),
    ("gender", "<U7", ()),
    ("mocap_frame_rate", "<i4", ()),
]


def real_npz(request: pytest.FixtureRequest) -> Path | None:
    """The real take's npz, None where the samples are absent (the rest of a test still runs)."""
    try:
        path = request.getfixturevalue("samples") / "beat2" / "2_scott_0_1_1.npz"
    except pytest.skip.Exception:
        return None
    return path if path.is_file() else None


def npz_layout(path: Path) -> list[tuple[str, str, tuple]]:
    """An npz's keys in order, with each array's dtype and shape (its frames as ``"T"``)."""
    with np.load(path) as z:
        frames = z["poses"].shape[0]
        return [
            (k, z[k].dtype.str, tuple("T" if n == frames else n for n in z[k].shape)) for k in z
        ]


def _test_wav(beat2_demo: Path) -> Path:
    return beat2_demo / "wave16k" / f"{_stems()[0][0]}.wav"


def test_match_writes_the_dataset_s_npz(beat2_db, beat2_demo, tmp_path, request):
    wav = _test_wav(beat2_demo)
    out, bvh = tmp_path / "out.npz", tmp_path / "out.bvh"
    result = invoke("match", wav, "--db", beat2_db, "-o", out)
    assert result.exit_code == 0, result.output
    frames = round(SECONDS * 30)
    assert result.output.startswith(f"wrote {out}: {frames} frames at 30 fps (")
    assert npz_layout(out) == DATASET_LAYOUT
    real = real_npz(request)
    if real is not None:  # the real take's keys, dtypes and shapes (its own length)
        assert npz_layout(out) == npz_layout(real)
    take = read_beat2_npz(out)  # valid for qpg's own reader
    assert take.num_frames == frames
    with np.load(out) as z:
        poses, trans = z["poses"], z["trans"]
        assert not np.any(z["expressions"]) and int(z["mocap_frame_rate"]) == 30
        assert (str(z["model"]), str(z["gender"])) == ("smplx2020", "neutral")
        with open_database(beat2_db) as db:  # no --speaker: the template's speaker's shape
            assert db.template_speaker == 1
            assert np.array_equal(z["betas"], db.speaker_betas(1))
    still = [JOINT_NAMES.index(j) for j in STILL]  # the pelvis, jaw and eyes at rest
    assert not np.any(poses.reshape(frames, 55, 3)[:, still])
    assert not np.any(trans)  # the played-back root is still
    # the rotations are those of the same match written as BVH at 30 fps
    assert invoke("match", wav, "--db", beat2_db, "-o", bvh, "--fps", 30).exit_code == 0
    converted = bvh_to_beat2(read_bvh(bvh), duration=SECONDS)
    assert np.abs(converted.poses - poses).max() < 1e-5
    # byte-identical reruns
    again = tmp_path / "again.npz"
    assert invoke("match", wav, "--db", beat2_db, "-o", again).exit_code == 0
    assert again.read_bytes() == out.read_bytes()


def test_an_npz_has_round_duration_x_30_frames_for_any_length(beat2_db, beat2_demo, tmp_path):
    from qpg_cli.audio import load_audio

    speech = load_audio(_test_wav(beat2_demo))
    with Matcher(beat2_db) as matcher:
        for seconds, fps in ((0.5, 60), (1.01, 60), (2.345, 24), (3.017, 60), (7.777, 30)):
            wav = tmp_path / f"{seconds}.wav"
            sf.write(wav, speech[: int(round(seconds * 16000))], 16000)
            out = tmp_path / f"{seconds}.npz"
            result = matcher.match(wav, out=out, options=MatchOptions(fps=fps))
            assert result.format == "npz" and result.fps == 30
            assert read_beat2_npz(out).num_frames == round(seconds * 30) == result.n_frames


def test_the_npz_is_the_same_file_from_match_many_the_api_and_the_service(
    beat2_db, beat2_demo, tmp_path
):
    from fastapi.testclient import TestClient

    from qpg_cli.match import match_many, match_speech
    from qpg_cli.serve import create_app

    wav = _test_wav(beat2_demo)
    cli = tmp_path / "cli.npz"
    assert invoke("match", wav, "--db", beat2_db, "-o", cli, "--speaker", 1).exit_code == 0
    result = invoke(
        "match-many", wav, "--db", beat2_db, "-d", tmp_path / "many", "--format", "npz",
        "--speaker", 1,
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert (tmp_path / "many" / f"{wav.stem}.npz").read_bytes() == cli.read_bytes()
    report = match_many(
        [wav], out_dir=tmp_path / "api", db=beat2_db, options=MatchOptions(speaker=1), format="npz"
    )
    assert report.results[0].result.out == tmp_path / "api" / f"{wav.stem}.npz"
    assert (tmp_path / "api" / f"{wav.stem}.npz").read_bytes() == cli.read_bytes()
    api = match_speech(wav, out=tmp_path / "api.npz", db=beat2_db, options=MatchOptions(speaker=1))
    assert api.out.read_bytes() == cli.read_bytes()
    with TestClient(create_app(beat2_db, warm_up=False)) as client:
        r = client.post(
            "/v1/match?format=npz",
            files={"speech": ("take.wav", wav.read_bytes())},
            data={"speaker": "1"},
        )
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "application/octet-stream"
        assert r.headers["content-disposition"] == 'attachment; filename="take.npz"'
        assert r.content == cli.read_bytes()


@pytest.mark.parametrize("character", ["beat", "zeggs"])
def test_a_beat2_match_onto_a_character_with_joints_smplx_lacks(
    character, beat2_db, beat2_demo, tmp_path, request
):
    """A BEAT or ZEGGS character has joints SMPL-X does not (a fourth spine joint): they stay at
    rest (the pairing once looked them up on the SMPL-X side and failed)."""
    if character == "beat":
        target = tmp_path / "beat.bvh"
        speaker = SPEAKERS[0]
        write_bvh(target, BvhMotion(demo_skeleton(speaker), 1 / 30, np.zeros((1, 228), np.float32)))
    else:
        target = request.getfixturevalue("samples") / "other" / "zeggs_067_Speech_2_x_1_0_30fps.bvh"
    out = tmp_path / "out.bvh"
    result = invoke("match", _test_wav(beat2_demo), "--db", beat2_db, "-o", out, "--target", target)
    assert result.exit_code == 0, result.output
    motion = read_bvh(out)
    assert motion.skeleton.same_topology(read_bvh(target).skeleton)
    assert motion.num_frames == round(SECONDS * 30)
    forearm = np.asarray(motion.values)[:, motion.skeleton.rotation_columns("RightForeArm")]
    assert np.ptp(forearm, axis=0).max() > 1.0  # the arms move


# errors ----------------------------------------------------------------------------------------


def test_beat2_build_without_the_model_says_what_it_needs(beat2_demo, tmp_path):
    out = tmp_path / "db.h5"
    result = invoke("build-db", beat2_demo, "-o", out, "--preset", "tiny")
    assert_one_error_line(
        result, "SMPLX_NEUTRAL_2020.npz", "https://smpl-x.is.tue.mpg.de", "--smplx-model"
    )
    assert not out.exists() and not list(tmp_path.iterdir())


def test_the_model_is_not_used_for_a_beat_folder(model, tmp_path):
    corpus = tmp_path / "beat"
    corpus.mkdir()
    said: list[str] = []
    with pytest.raises(CorpusError, match="no usable take found"):
        build_database(
            corpus, out=tmp_path / "db.h5", smplx_model=model, additional=True, warn=said.append
        )
    assert said == [
        f"{corpus}: not a BEAT2 folder (no smplxflame_30/), so {option} is not used"
        for option in ("--smplx-model", "--additional")
    ]


def _copy(root: Path, tmp_path: Path) -> Path:
    copy = tmp_path / root.name
    shutil.copytree(root, copy)
    return copy


@pytest.mark.parametrize("damage", ["shape", "nan"])
def test_a_bad_npz_stops_the_build_naming_it(damage, beat2_demo, model, tmp_path):
    root = _copy(beat2_demo, tmp_path)
    npz = root / "smplxflame_30" / f"{_stems()[2][0]}.npz"  # a training take
    arrays = dict(np.load(npz))
    if damage == "shape":  # found from the headers, before any stage
        arrays["poses"] = arrays["poses"][:, :160]
        expected = "poses has shape (600, 160), expected (T, 165)"
    else:  # found when the features stage reads the take, as for a BVH
        arrays["poses"][7, 4] = np.nan
        expected = "poses holds a non-finite value (frame 7)"
    with open(npz, "wb") as fh:
        np.savez(fh, **arrays)
    out = tmp_path / "db" / "db.h5"
    result = invoke("build-db", root, "-o", out, "--preset", "tiny", "--smplx-model", model)
    assert_one_error_line(result, f"{npz}: {expected}")
    assert not out.exists() and not (tmp_path / "db" / "db.h5.partial").exists()


def test_additional_takes_train_only_when_asked(beat2_demo, model, tmp_path):
    root = _copy(beat2_demo, tmp_path)
    stems = _stems()
    # the csv calls the training takes "additional": left out, so nothing trains
    rows = [f"{stem},{'additional' if split == 'train' else split}" for stem, split in stems]
    (root / "train_test_split.csv").write_text("id,type\n" + "\n".join(rows) + "\n")
    result = invoke(
        "build-db", root, "-o", tmp_path / "db.h5", "--preset", "tiny", "--smplx-model", model
    )
    assert_one_error_line(result, "no training takes after the", "train_test_split.csv")
    takes, split = discover_beat2(root, additional=True)
    assert [split[t.stem] for t in takes] == [s for _, s in stems]
    takes, split = discover_beat2(root)
    assert sorted(split[t.stem] for t in takes) == ["test", "unused", "unused", "val"]


def test_models_of_a_beat_database_are_refused(demo_db, beat2_demo, model, tmp_path):
    out = tmp_path / "db.h5"
    result = invoke(
        "build-db", beat2_demo, "-o", out, "--smplx-model", model, "--models-from", demo_db
    )
    assert_one_error_line(result, "cannot lend its models", "beat layout", "beat2 layout")
    assert not out.exists()
    with open_database(demo_db) as db:  # a BEAT database records no layout
        assert "layout" not in db.config and "skeleton/betas" not in db.h5


def test_a_beat2_database_whose_joints_disagree_with_its_features_is_refused(beat2_db, tmp_path):
    copy = tmp_path / "copy.h5"
    shutil.copy(beat2_db, copy)
    with h5py.File(copy, "r+") as h5:
        config = json.loads(h5.attrs["config"])
        config["upper_body_joints"] = config["upper_body_joints"][:-1]
        h5.attrs["config"] = json.dumps(config, sort_keys=True)
    with pytest.raises(
        DatabaseError, match=r"norm_mean has shape \(117,\), expected \(F,\); F = 108"
    ):
        open_database(copy)


# the real sample -------------------------------------------------------------------------------


def test_the_real_sample_builds_and_matches_with_a_synthetic_model(samples, model, tmp_path):
    stem = "2_scott_0_1_1"
    npz = samples / "beat2" / f"{stem}.npz"
    if not npz.is_file():
        pytest.skip(f"{npz} not found")
    root = tmp_path / "beat_english_v2.0.0"
    for folder, source in (
        ("smplxflame_30", npz),
        ("wave16k", samples / "beat" / f"{stem}.wav"),
        ("textgrid", samples / "beat" / f"{stem}.TextGrid"),
    ):
        (root / folder).mkdir(parents=True)
        shutil.copy(source, root / folder)
    (root / "train_test_split.csv").write_text(f"id,type\n{stem},train\n")
    result = invoke("inspect", root)
    assert "  motion: 1906 frames at 30 fps (63.533 s) in 1 take" in result.output.splitlines()
    db = tmp_path / "real.h5"
    result = invoke("build-db", root, "-o", db, "--preset", "tiny", "--smplx-model", model)
    assert result.exit_code == 0, result.output
    with open_database(db) as database:
        assert np.array_equal(database.speaker_betas(2), read_beat2_npz(npz).betas)
        assert database.speakers == [2]
    out = tmp_path / "out.bvh"
    wav = root / "wave16k" / f"{stem}.wav"
    result = invoke("match", wav, "--db", db, "-o", out, "--speaker", 2)
    assert result.exit_code == 0, result.output
    motion = read_bvh(out)
    assert motion.skeleton.names[:2] == ["root", "pelvis"] and len(motion.skeleton.names) == 56
    assert motion.num_frames == round(sf.info(wav).duration * 60)
    # the dataset's npz: the real file's keys, dtypes and shapes, as long as the speech (the
    # wav is 0.6 s longer than the take's motion)
    result = invoke("match", wav, "--db", db, "-o", tmp_path / "out.npz", "--speaker", 2)
    assert result.exit_code == 0, result.output
    assert npz_layout(tmp_path / "out.npz") == npz_layout(npz) == DATASET_LAYOUT
    ours = read_beat2_npz(tmp_path / "out.npz")
    assert ours.num_frames == round(sf.info(wav).duration * 30)
    assert np.array_equal(ours.betas, read_beat2_npz(npz).betas)  # the speaker's shape
