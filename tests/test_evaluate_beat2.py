"""Evaluation on BEAT2: a plan of a BEAT2 database and corpus run end to end (gt, full, random)
and scored on the SMPL-X upper body and fingers; ``qpg score`` on folders of BEAT2 npz; the
skeleton's source (the model file or the database's stored shapes); the stick figure and the
contact sheet of SMPL-X motion."""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from cli_helpers import assert_one_error_line, invoke
from qpg_cli import evaluate as ev
from qpg_cli.bvh import read_bvh, write_bvh
from qpg_cli.errors import InputError
from qpg_cli.evaluate.motion import hand_joints
from qpg_cli.features import body_frame, joint_positions
from qpg_cli.layout import (
    BEAT,
    BEAT2,
    SMPLX_HAND_JOINTS,
    SMPLX_UPPER_BODY_JOINTS,
    layout_of_skeleton,
)
from qpg_cli.render import render_sheet
from qpg_cli.render.stick import stick_build
from qpg_cli.smplx.beat2_npz import read_beat2_npz, write_beat2_npz
from qpg_cli.smplx.joints import JOINT_NAMES
from smplx_helpers import write_model

FAST = ev.ScoreParams(fgd_epochs=3)
SYSTEMS = ("full", "random")
SECONDS = 8.0
# the demo's five takes of speaker 1: its csv's val take is made a second test take
TEST_STEMS = ("1_alba_0_1_1", "1_alba_0_57_57")


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_model(tmp_path_factory.mktemp("model") / "SMPLX_NEUTRAL_2020.npz")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo corpus as BEAT2: one speaker, five takes of 8 s, 3 train and 2 test."""
    root = tmp_path_factory.mktemp("beat2") / "beat_english_v2.0.0"
    result = invoke(
        "demo-corpus", root, "--layout", "beat2", "--speakers", 1, "--takes", 5,
        "--seconds", SECONDS,
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    csv = root / "train_test_split.csv"
    csv.write_text(csv.read_text().replace(",val", ",test"))
    return root


@pytest.fixture(scope="module")
def db(corpus: Path, model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("db") / "beat2.h5"
    result = invoke("build-db", corpus, "-o", out, "--preset", "tiny", "--smplx-model", model)
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def evaluated(corpus: Path, db: Path, tmp_path_factory: pytest.TempPathFactory):
    """The BEAT2 database's test split evaluated for gt, full and random, and scored."""
    out = tmp_path_factory.mktemp("eval") / "out"
    plan = ev.plan_evaluation(db, corpus, systems=SYSTEMS, out_dir=out)
    return plan, ev.evaluate(plan, params=FAST)


# the plan ----------------------------------------------------------------------------------


def test_plan_of_a_beat2_database_lists_its_npz_takes_and_their_skeleton(
    evaluated, corpus, db, model
):
    plan, _ = evaluated
    assert tuple(t.stem for t in plan.takes) == TEST_STEMS
    assert len(plan.train) == 3 and len(plan.bodies) == 1  # one speaker, one body shape
    for take in (*plan.takes, *plan.train):
        assert take.bvh is None and take.body == 0
        assert Path(take.npz) == corpus / "smplxflame_30" / f"{take.stem}.npz"
        assert take.motion_file == take.npz
    assert ev.read_plan(plan.path) == plan
    # the database's stored shape gives the skeleton the model file gives (the build's numbers)
    with_model = ev.plan_evaluation(
        db, corpus, systems=SYSTEMS, out_dir=plan.out_dir, smplx_model=model
    )
    assert with_model == plan
    assert f"$(QPG) eval-take {plan.path} gt {TEST_STEMS[0]}" in plan.makefile.read_text()


def test_a_take_whose_body_shape_the_database_lacks_needs_the_model(
    evaluated, corpus, db, model, tmp_path
):
    plan, _ = evaluated
    other = tmp_path / "other.h5"
    shutil.copy2(db, other)
    with h5py.File(other, "a") as h5:
        h5["skeleton/betas"][0, 0] += 0.5  # no take has this shape
    with pytest.raises(InputError, match=r"take 1_alba_0_1_1: the database does not store"):
        ev.plan_evaluation(other, corpus, systems=SYSTEMS, out_dir=tmp_path / "o")
    result = invoke("eval-plan", other, corpus, "-d", tmp_path / "o")
    assert_one_error_line(result, "1_alba_0_1_1", "--smplx-model")
    # with the model file the skeleton is computed, as the build computed it
    result = invoke("eval-plan", other, corpus, "-d", tmp_path / "o", "--smplx-model", model)
    assert result.exit_code == 0, result.output
    assert ev.read_plan(tmp_path / "o" / "plan.json").bodies == plan.bodies


# the outputs and the scores ------------------------------------------------------------------


def test_gt_is_the_take_on_its_smplx_skeleton_at_30_fps(evaluated, corpus):
    plan, _ = evaluated
    for take in plan.takes:
        gt = read_bvh(plan.output("gt", take.stem))
        assert gt.skeleton.names == ["root", *_depth_first_names()]
        assert round(1 / gt.frame_time) == 30 and gt.num_frames == take.n_frames // 2
        assert len(joint_positions(gt, joints=SMPLX_UPPER_BODY_JOINTS, fps=60)) == take.n_frames
        source = read_beat2_npz(corpus / "smplxflame_30" / f"{take.stem}.npz")
        assert gt.num_frames <= source.num_frames
        assert plan.output("gt", take.stem).with_suffix(".wav").is_file()
        for system in SYSTEMS:
            out = read_bvh(plan.output(system, take.stem))
            assert ev.skeleton_difference(gt.skeleton, out.skeleton) is None


def _depth_first_names() -> list[str]:
    from qpg_cli.smplx.joints import depth_first_order

    return [JOINT_NAMES[j] for j in depth_first_order()]


def test_scores_are_on_the_smplx_upper_body_and_fingers(evaluated):
    plan, result = evaluated
    gt, full, random = (result.systems[s] for s in ("gt", *SYSTEMS))
    assert (gt["hellinger"], gt["fgd_feature"], gt["fgd_raw"]) == (0.0, 0.0, 0.0)
    assert gt["hand_hellinger"] == 0.0
    for s in (full, random):
        assert s["hellinger"] > 0 and s["fgd_feature"] > 0 and s["fgd_raw"] > 0
        assert s["hand_hellinger"] > 0 and s["clips"] == result.reference["clips"] > 2
    assert result.systems["random"]["transitions"]["switches"] > 0
    data = json.loads((Path(plan.out_dir) / "results.json").read_text())
    ref = data["reference"]
    assert ref["layout"] == "beat2" and ref["takes"] == list(TEST_STEMS)
    assert tuple(ref["joints"]) == SMPLX_UPPER_BODY_JOINTS
    assert tuple(ref["hand_joints"]) == SMPLX_HAND_JOINTS
    # the extractor was trained on the database's training takes, on the 13 joints
    with h5py.File(Path(plan.out_dir) / "fgd_extractor.h5") as h5:
        assert json.loads(h5.attrs["params"])["joints"] == list(SMPLX_UPPER_BODY_JOINTS)
        assert h5["mean"].shape == (3 * len(SMPLX_UPPER_BODY_JOINTS),)
        assert "3 training takes" in h5.attrs["source"]


def test_the_hands_are_the_smplx_wrists_and_fingers(evaluated):
    plan, _ = evaluated
    skeleton = read_bvh(plan.output("gt", TEST_STEMS[0])).skeleton
    names = [skeleton.names[j] for j in hand_joints(skeleton)]
    fingers = [n for n in JOINT_NAMES[25:55]]  # the 30 finger joints of both hands
    assert sorted(names) == sorted([*SMPLX_HAND_JOINTS, *fingers])


def test_the_global_orientation_is_not_scored(evaluated, tmp_path):
    """The pelvis's rotation (SMPL-X's global orientation) is left out as BEAT's Hips is: a
    prediction turned as a whole scores as the reference."""
    plan, _ = evaluated
    ref, pred = tmp_path / "gt", tmp_path / "turned"
    ref.mkdir()
    pred.mkdir()
    for stem in TEST_STEMS:
        gt = read_bvh(plan.output("gt", stem))
        shutil.copy2(plan.output("gt", stem), ref / f"{stem}.bvh")
        values = gt.values.copy()
        cols = gt.skeleton.rotation_columns("pelvis")
        values[:, cols] += np.float32(35.0)
        write_bvh(pred / f"{stem}.bvh", gt.with_values(values))
    s = ev.score_folders(ref, [pred], params=FAST).systems["turned"]
    assert (s["hellinger"], s["fgd_feature"], s["fgd_raw"]) == (0.0, 0.0, 0.0)


def test_the_cli_runs_and_scores_a_beat2_plan(evaluated, corpus, db, tmp_path):
    out = tmp_path / "cli"
    result = invoke("eval-plan", db, corpus, "--systems", "full", "-d", out)
    assert result.exit_code == 0, result.output
    assert "2 test takes x 2 systems" in result.output
    for system in ("gt", "full"):
        for stem in TEST_STEMS:
            result = invoke("eval-take", out / "plan.json", system, stem)
            assert result.exit_code == 0, result.output
    plan, _ = evaluated
    for stem in TEST_STEMS:  # the same outputs as the in-process run
        for system in ("gt", "full"):
            assert (out / system / f"{stem}.bvh").read_bytes() == plan.output(
                system, stem
            ).read_bytes()
    result = invoke(
        "score", out / "gt", out / "full", "--plan", out / "plan.json", "--fgd-epochs", 3
    )
    assert result.exit_code == 0, result.output
    scored = json.loads((out / "results.json").read_text())["systems"]["full"]
    ran = json.loads((Path(plan.out_dir) / "results.json").read_text())["systems"]["full"]
    assert scored["fgd_raw"] == ran["fgd_raw"] and scored["hellinger"] == ran["hellinger"]


# qpg score on npz folders ------------------------------------------------------------------


@pytest.fixture(scope="module")
def npz_folders(evaluated, corpus, tmp_path_factory: pytest.TempPathFactory):
    """The test takes as BEAT2 npz (the corpus's, cut to the gt's length, with the audio), and
    ``full``'s outputs converted to npz with the speaker's shape."""
    from qpg_cli.smplx.convert import bvh_to_beat2

    plan, _ = evaluated
    root = tmp_path_factory.mktemp("npz")
    gt, full = root / "gt", root / "full"
    gt.mkdir()
    full.mkdir()
    for stem in TEST_STEMS:
        take = read_beat2_npz(corpus / "smplxflame_30" / f"{stem}.npz")
        n = read_bvh(plan.output("gt", stem)).num_frames
        cut = replace(
            take, poses=take.poses[:n], trans=take.trans[:n], expressions=take.expressions[:n]
        )
        write_beat2_npz(gt / f"{stem}.npz", cut)
        shutil.copy2(plan.output("gt", stem).with_suffix(".wav"), gt / f"{stem}.wav")
        motion = read_bvh(plan.output("full", stem))
        write_beat2_npz(full / f"{stem}.npz", bvh_to_beat2(motion, betas=take.betas))
    return gt, full


def test_score_reads_npz_folders_with_the_model_or_the_database(
    evaluated, npz_folders, model, tmp_path
):
    plan, _ = evaluated
    gt, full = npz_folders
    copy = tmp_path / "copy"
    shutil.copytree(gt, copy)
    by_model = ev.score_folders(gt, [copy, full], params=FAST, smplx_model=model)
    same = by_model.systems["copy"]
    assert (same["hellinger"], same["fgd_feature"], same["fgd_raw"]) == (0.0, 0.0, 0.0)
    assert same["hand_hellinger"] == 0.0 and by_model.reference["layout"] == "beat2"
    assert by_model.systems["full"]["fgd_raw"] > 0
    # the npz reference is the gt BVH's motion: full scores (nearly) as it does against the BVH
    bvh = ev.score_folders(Path(plan.out_dir) / "gt", [full], params=FAST).systems["full"]
    assert by_model.systems["full"]["hellinger"] == pytest.approx(bvh["hellinger"], abs=1e-3)
    # without a model file, the plan's database gives the speaker's stored skeleton: the same
    by_db = ev.score_folders(gt, [copy, full], params=FAST, plan=plan)
    assert by_db.systems["full"]["hellinger"] == by_model.systems["full"]["hellinger"]


def test_an_npz_prediction_is_read_on_its_reference_skeleton(evaluated, npz_folders, tmp_path):
    """A prediction scored on the reference's bones needs no model file: only its rotations
    count, read on the reference take's skeleton."""
    plan, _ = evaluated
    gt, _ = npz_folders
    s = ev.score_folders(Path(plan.out_dir) / "gt", [gt], params=FAST).systems["gt"]
    assert s["hellinger"] < 1e-3 and s["hand_hellinger"] < 1e-3
    # its own bones are the model's for its shape: asked for without one, one line says so
    result = invoke("score", Path(plan.out_dir) / "gt", gt, "-o", tmp_path / "r", "--bones", "own")
    assert_one_error_line(result, f"{gt / TEST_STEMS[0]}.npz", "--smplx-model")
    assert not (tmp_path / "r").exists()


def test_an_npz_reference_without_a_skeleton_is_one_line(npz_folders, tmp_path):
    gt, full = npz_folders
    result = invoke("score", gt, full, "-o", tmp_path / "r")
    line = assert_one_error_line(result, f"{gt / TEST_STEMS[0]}.npz", "--smplx-model", "--plan")
    assert "SMPL-X model" in line
    assert not (tmp_path / "r").exists()


def test_score_cli_takes_the_model_file(npz_folders, model, tmp_path):
    gt, full = npz_folders
    out = tmp_path / "r"
    result = invoke("score", gt, full, "-o", out, "--smplx-model", model, "--fgd-epochs", 3)
    assert result.exit_code == 0, result.output
    assert json.loads((out / "results.json").read_text())["reference"]["takes_with_audio"] == 2


def test_a_take_given_as_both_bvh_and_npz_is_refused(evaluated, npz_folders, tmp_path):
    plan, _ = evaluated
    gt, _ = npz_folders
    both = tmp_path / "both"
    shutil.copytree(gt, both)
    shutil.copy2(plan.output("gt", TEST_STEMS[0]), both / f"{TEST_STEMS[0]}.bvh")
    with pytest.raises(InputError, match=r"holds both 1_alba_0_1_1\.bvh and 1_alba_0_1_1\.npz"):
        ev.score_folders(both, [gt], params=FAST)


def _make_eval_commands(*variables: str) -> list[str]:
    """The build-db and eval-plan lines ``make -n eval`` prints (nothing is run)."""
    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        ["make", "-n", "-C", str(repo), "eval", *variables],
        capture_output=True,
        text=True,
        check=False,  # the recursive make of eval.mk runs even under -n, and finds no plan
    )
    return [line for line in out.stdout.splitlines() if " build-db " in line or "eval-plan" in line]


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_make_eval_passes_the_smplx_model_and_the_csv_split():
    build, plan = _make_eval_commands("CORPUS=beat2", "SPEAKERS=2", "SMPLX_MODEL=m.npz")
    assert "build-db beat2 --speakers 2" in build and "--smplx-model m.npz" in build
    assert "--split" not in build  # a BEAT2 folder's csv (and BEAT's default rule, beat)
    assert "--smplx-model m.npz" in plan
    build, plan = _make_eval_commands("CORPUS=beat", "SPLIT_RULE=qpgesture")
    assert "--split qpgesture" in build and "--smplx-model" not in build + plan


# layouts of files, the renderer -----------------------------------------------------------------


def test_layout_of_a_skeleton_by_its_joint_names(evaluated):
    plan, _ = evaluated
    smplx = read_bvh(plan.output("gt", TEST_STEMS[0])).skeleton
    assert layout_of_skeleton(smplx.names) == BEAT2
    assert layout_of_skeleton(["Hips", *BEAT.upper_body]) == BEAT
    assert layout_of_skeleton(["Hips", "Spine"]) == BEAT  # neither: BEAT's, whose joints it lacks


def test_body_frame_holds_the_pelvis_and_leaves_beat_motion_as_it_is(evaluated, beat_motion):
    plan, _ = evaluated
    assert body_frame(beat_motion, joints=BEAT.upper_body) is beat_motion
    gt = read_bvh(plan.output("gt", TEST_STEMS[0]))
    held = body_frame(gt, joints=BEAT2.upper_body)
    pelvis = gt.skeleton.rotation_columns("pelvis")
    assert np.any(gt.values[:, pelvis] != 0) and np.all(held.values[:, pelvis] == 0)
    others = np.setdiff1d(np.arange(gt.values.shape[1]), pelvis)
    assert np.array_equal(held.values[:, others], gt.values[:, others])
    # a skeleton that is not the layout's (one joint missing) is left as it is
    assert body_frame(gt, joints=(*BEAT2.upper_body, "no_such_joint")) is gt


def test_stick_figure_and_sheet_of_smplx_motion(evaluated, tmp_path):
    """The SMPL-X upper body is drawn strong, the figure faces its rest direction whatever the
    global orientation, and the sheet plots the SMPL-X wrists (refused before: no RightHand)."""
    plan, _ = evaluated
    path = plan.output("gt", TEST_STEMS[0])
    gt = read_bvh(path)
    stick = stick_build(gt, label="gt", path=path)
    strong = {stick.names[i] for i in _points(stick, strong=True)}
    assert set(SMPLX_UPPER_BODY_JOINTS) <= strong
    assert not strong & {"left_index1", "right_knee", "jaw"}  # fingers and legs thin
    assert stick.head is not None and stick.names[stick.head[0]] == "head"
    turned = gt.with_values(gt.values.copy())
    turned.values[:, gt.skeleton.rotation_columns("pelvis")] += np.float32(40.0)
    again = stick_build(turned, label="turned", path=path)
    assert np.allclose(again.positions, stick.positions, atol=1e-3)
    out = render_sheet(path, tmp_path / "sheet.png", poses=3)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _points(stick, *, strong: bool) -> set[int]:
    """The points of the strong (or thin) polylines."""
    return {int(p) for _, s, chain in stick.groups if s == strong for p in chain if p >= 0}
