"""Evaluation: plans, per-take runs of every system, resumption, and the scores' files."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from qpg_cli import evaluate as ev
from qpg_cli.bvh import Skeleton, read_bvh, write_bvh
from qpg_cli.constants import FRAMES_PER_CODE
from qpg_cli.database import open_database
from qpg_cli.errors import CorpusError, InputError
from qpg_cli.features import joint_positions

# A short extractor training: the tests check plumbing and exact zeros, not FGD quality.
FAST = ev.ScoreParams(fgd_epochs=3)
SYSTEMS = ("full", "full-vqvae", "random", "reconstructed")
STEM = "1_alba_0_1_1"  # the one test take of the demo_corpus fixture


@pytest.fixture(scope="module")
def evaluated(demo_corpus: Path, demo_db: Path, tmp_path_factory: pytest.TempPathFactory):
    """One uninterrupted evaluation of the demo database's test split."""
    out = tmp_path_factory.mktemp("eval") / "out"
    plan = ev.plan_evaluation(demo_db, demo_corpus, systems=SYSTEMS, out_dir=out)
    result = ev.evaluate(plan, params=FAST)
    return plan, result


def test_plan_lists_the_test_takes_and_writes_a_makefile(evaluated, demo_db: Path):
    plan, _ = evaluated
    assert [t.stem for t in plan.takes] == [STEM]
    assert plan.systems == ("gt", *SYSTEMS)  # the reference is always part of it
    with open_database(demo_db) as db:
        rec = db.takes[plan.takes[0].index]
        assert (rec.stem, rec.split, rec.n_frames) == (STEM, "test", plan.takes[0].n_frames)
        assert len(plan.train) == sum(t.split == "train" for t in db.takes)
    assert ev.read_plan(plan.path) == plan
    makefile = plan.makefile.read_text()
    for system in plan.systems:
        target = f"{plan.output(system, STEM)}:"
        assert target in makefile
        assert f"$(QPG) eval-take {plan.path} {system} {STEM}" in makefile
    assert f"$(QPG) score {Path(plan.out_dir) / 'gt'}" in makefile
    # rewriting an unchanged plan keeps the time stamps that make relies on
    before = (plan.path.stat().st_mtime_ns, plan.makefile.stat().st_mtime_ns)
    ev.write_plan(plan)
    assert (plan.path.stat().st_mtime_ns, plan.makefile.stat().st_mtime_ns) == before


def test_a_beat_plan_is_written_as_before_beat2(evaluated):
    """BEAT2's keys (each take's npz and body, the plan's bodies) are not in a BEAT plan, so a
    BEAT plan's file is the one earlier versions wrote."""
    plan, _ = evaluated
    data = json.loads(plan.path.read_text())
    assert "bodies" not in data and plan.bodies == ()
    keys = {"stem", "index", "bvh", "wav", "transcript", "start_frame", "n_frames"}
    assert all(set(t) == keys for t in (*data["takes"], *data["train"]))
    assert (
        "layout" not in json.loads((Path(plan.out_dir) / "results.json").read_text())["reference"]
    )


def test_every_system_has_the_reference_length_and_skeleton(evaluated):
    plan, _ = evaluated
    gt = read_bvh(plan.output("gt", STEM))
    ref = joint_positions(gt, fps=60)
    assert len(ref) == plan.takes[0].n_frames
    for system in SYSTEMS:
        motion = read_bvh(plan.output(system, STEM))
        assert ev.skeleton_difference(gt.skeleton, motion.skeleton) is None
        assert len(joint_positions(motion, fps=60)) == len(ref)
    wav = plan.output("gt", STEM).with_suffix(".wav")
    assert wav.is_file() and plan.output("gt", STEM).with_suffix(".TextGrid").is_file()


def test_gt_scores_zero_and_the_generated_systems_do_not(evaluated):
    _, result = evaluated
    gt = result.systems["gt"]
    assert (gt["hellinger"], gt["fgd_feature"], gt["fgd_raw"]) == (0.0, 0.0, 0.0)
    for system in SYSTEMS:
        s = result.systems[system]
        assert s["hellinger"] > 0 and s["fgd_feature"] > 0 and s["fgd_raw"] > 0
        assert s["clips"] == result.reference["clips"] > 2
    # the reference's own beats follow its speech (planted in the demo corpus): BeatAlign is
    # reported with its shifted null and a z-score
    ba = gt["beat_align"]
    assert ba["takes"] == 1 and ba["null_std"] > 0
    assert ba["z"] == pytest.approx((ba["value"] - ba["null_mean"]) / ba["null_std"])


def test_whole_skeleton_scores_tell_playback_from_the_vqvae_decode(evaluated):
    """The hands, the moving channels and the switches: what the 15-joint scores cannot see."""
    _, result = evaluated
    ref, systems = result.reference, result.systems
    gt, full, vqvae = systems["gt"], systems["full"], systems["full-vqvae"]
    assert gt["hand_hellinger"] == 0.0 and gt["moving_channels"] == ref["moving_channels"]
    assert gt["transitions"] is None  # a corpus take has no trace: nothing switched
    assert systems["reconstructed"]["transitions"] is None  # one take's codes, no switch
    # playback moves the fingers the corpus moves; the VQ-VAE decode leaves them at rest
    assert ref["moving_channels"] > 60
    assert full["moving_channels"] >= 0.9 * ref["moving_channels"]
    assert vqvae["moving_channels"] <= 50 < full["moving_channels"]
    assert 0 < full["hand_hellinger"] < vqvae["hand_hellinger"]
    # switches read from the traces: playback's inertialized switches, every VQ-VAE step,
    # every random segment; their jerk is reported against the reference's 99th percentile
    for name in ("full", "full-vqvae", "random"):
        t = systems[name]["transitions"]
        assert t["switches"] > 0 and t["jerk"] > 0
        assert t["ratio"] == pytest.approx(t["jerk"] / ref["jerk_p99"])
    seconds = ref["seconds"]
    assert vqvae["transitions"]["switches"] == pytest.approx(seconds / (4 * 8 / 60), abs=1)
    assert full["transitions"]["switches"] <= vqvae["transitions"]["switches"]


def _folders(tmp_path: Path) -> tuple[Path, Path]:
    """An empty reference and prediction folder for ``score_folders``."""
    ref, pred = tmp_path / "ref", tmp_path / "pred"
    ref.mkdir()
    pred.mkdir()
    return ref, pred


def _without_fingers(motion):
    """The motion on its skeleton cut below the wrists (a 15-joint exporter's file)."""
    from qpg_cli.evaluate.motion import hand_joints

    skeleton = motion.skeleton
    wrists = {skeleton.index(name) for name in ("RightHand", "LeftHand")}
    drop = set(hand_joints(skeleton)) - wrists
    kept = [j for j in range(len(skeleton.joints)) if j not in drop]
    new_index = {old: new for new, old in enumerate(kept)}
    joints = []
    for j in kept:
        joint = skeleton.joints[j]
        parent = -1 if joint.parent < 0 else new_index[joint.parent]
        end = (0.0, 5.0, 0.0) if j in wrists else joint.end_site
        joints.append(replace(joint, parent=parent, end_site=end))
    columns = np.concatenate([skeleton.channel_columns(skeleton.joints[j].name) for j in kept])
    return replace(motion, skeleton=Skeleton(tuple(joints)), values=motion.values[:, columns])


def test_a_skeleton_without_fingers_is_scored_on_its_wrists_and_its_own_channels(
    evaluated, tmp_path
):
    plan, _ = evaluated
    ref, pred = _folders(tmp_path)
    shutil.copy2(plan.output("gt", STEM), ref / f"{STEM}.bvh")
    full = read_bvh(plan.output("full", STEM))
    write_bvh(pred / f"{STEM}.bvh", _without_fingers(full))
    shutil.copy2(plan.output("full", STEM), ref / "other.bvh")  # a second take, other layout
    write_bvh(pred / "other.bvh", full)
    twice = tmp_path / "twice"
    twice.mkdir()
    for stem in (STEM, "other"):
        write_bvh(twice / f"{stem}.bvh", full)
    systems = ev.score_folders(ref, [pred, ref, twice], params=FAST).systems  # one extractor
    scored, same, unstripped = systems["pred"], systems["ref"], systems["twice"]
    # the take without fingers is scored on its wrists alone: the hands differ from the ref's
    assert same["hand_hellinger"] == 0.0 < scored["hand_hellinger"]
    # channels pooled by name across the two layouts: the finger channels the full take moves
    # still count, and those both takes have, once
    assert scored["moving_channels"] == unstripped["moving_channels"] > 60
    assert scored["transitions"] is None  # no trace beside the files


def test_results_json_md_txt_and_plots_are_written(evaluated):
    plan, result = evaluated
    out = Path(plan.out_dir)
    data = json.loads((out / "results.json").read_text())
    assert list(data["systems"]) == list(plan.systems)
    assert data["parameters"] == asdict(FAST)
    assert data["extractor"]["file"] == "fgd_extractor.h5"
    assert data["systems"]["full"]["folder"] == "full"
    assert data["reference"]["takes"] == [STEM]
    assert data["paper"]["QPGesture"]["fgd_feature"] == 19.921
    md = (out / "results.md").read_text()
    header = "| system | Hellinger↓ | FGD feature↓ | FGD raw↓ |"
    assert md.count(header) == 1
    assert "| gt | 0.000 | 0.000 | 0.000 |" in md
    assert "| QPGesture | 0.136 | 19.921 | 5742.281 |" in md
    moving = data["reference"]["moving_channels"]
    assert f"| gt | 0.000 | {moving} of {moving} | – | – | – |" in md
    txt = (out / "results.txt").read_text().splitlines()
    assert txt[1:] == ev.format_table(result)[1:]
    for system in plan.systems:
        png = out / f"speed_{system}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_interrupted_batch_resumes_to_the_same_table(
    evaluated, demo_corpus: Path, demo_db: Path, tmp_path: Path, monkeypatch
):
    plan_a, _ = evaluated
    out = tmp_path / "out"
    plan = ev.plan_evaluation(demo_db, demo_corpus, systems=SYSTEMS, out_dir=out)
    out.mkdir()
    # the same data and parameters: the stored extractor is reused, not retrained
    shutil.copy2(Path(plan_a.out_dir) / "fgd_extractor.h5", out / "fgd_extractor.h5")
    stamp = (out / "fgd_extractor.h5").stat().st_mtime_ns

    import qpg_cli.decode

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(qpg_cli.decode, "decode_motion", interrupt)
    with pytest.raises(KeyboardInterrupt):
        ev.run_plan(plan)  # gt and full are done, random is interrupted
    monkeypatch.undo()
    assert plan.output("full", STEM).is_file()
    assert not plan.output("random", STEM).exists()
    assert not list(out.rglob("*.tmp"))  # nothing partial is left behind
    assert ev.stale_outputs(plan) == [("random", STEM), ("reconstructed", STEM)]
    redone = ev.run_plan(plan)
    assert redone == [plan.output("random", STEM), plan.output("reconstructed", STEM)]
    assert ev.stale_outputs(plan) == []
    ev.evaluate(plan, params=FAST)
    assert (out / "fgd_extractor.h5").stat().st_mtime_ns == stamp
    a = (Path(plan_a.out_dir) / "results.json").read_bytes()
    assert (out / "results.json").read_bytes() == a
    for name in ("results.md", "results.txt", "speed_full.png", "speed_random.png"):
        assert (out / name).read_bytes() == (Path(plan_a.out_dir) / name).read_bytes()
    # a newer database makes every output made from it stale, in make's order
    future = plan.output("reconstructed", STEM).stat().st_mtime + 10
    shutil.copy2(demo_db, tmp_path / "db.h5")
    os.utime(tmp_path / "db.h5", (future, future))
    moved = replace(plan, database=str(tmp_path / "db.h5"))
    assert ev.stale_outputs(moved) == [(s, STEM) for s in moved.systems]


def test_a_take_run_alone_equals_the_batch_with_one_matcher(
    evaluated, demo_corpus, demo_db, tmp_path
):
    """``run_plan`` shares one Matcher across takes; ``qpg eval-take`` opens its own."""
    plan_a, _ = evaluated
    plan = ev.plan_evaluation(demo_db, demo_corpus, systems=SYSTEMS, out_dir=tmp_path / "out")
    ev.write_plan(plan)
    ev.run_take(plan.path, "gt", STEM)
    alone = ev.run_take(plan.path, "full", STEM)
    assert alone.read_bytes() == plan_a.output("full", STEM).read_bytes()


def test_score_identical_folders_gives_zero_and_reuses_its_extractor(evaluated, tmp_path):
    plan, _ = evaluated
    ref = tmp_path / "ref"
    ref.mkdir()
    shutil.copy2(plan.output("gt", STEM), ref / f"{STEM}.bvh")
    copy = tmp_path / "copy"
    shutil.copytree(ref, copy)
    extractor = tmp_path / "fgd.h5"
    result = ev.score_folders(ref, [copy], extractor=extractor, params=FAST)
    s = result.systems["copy"]
    assert (s["hellinger"], s["fgd_feature"], s["fgd_raw"]) == (0.0, 0.0, 0.0)
    assert s["beat_align"]["value"] is None  # no audio in the folder: no BeatAlign
    assert "reference folder itself" in result.extractor["source"]
    stamp = extractor.stat().st_mtime_ns
    again = ev.score_folders(ref, [copy], extractor=extractor, params=FAST)
    assert extractor.stat().st_mtime_ns == stamp
    assert again.systems == result.systems
    ev.score_folders(ref, [copy], extractor=extractor, params=replace(FAST, fgd_epochs=2))
    assert extractor.stat().st_mtime_ns != stamp  # other parameters: retrained


def test_prediction_folder_missing_takes_names_them(evaluated, tmp_path):
    plan, _ = evaluated
    ref, pred = _folders(tmp_path)
    for stem in ("take_a", "take_b", "take_c"):
        shutil.copy2(plan.output("gt", STEM), ref / f"{stem}.bvh")
    shutil.copy2(plan.output("full", STEM), pred / "take_b.bvh")
    with pytest.raises(InputError, match=r"lacks 2 of the reference's 3 takes: take_a, take_c"):
        ev.score_folders(ref, [pred], params=FAST)


def _reparented(skeleton: Skeleton, joint: str, new_parent: str) -> Skeleton:
    names = skeleton.names
    joints = list(skeleton.joints)
    i = names.index(joint)
    joints[i] = replace(joints[i], parent=names.index(new_parent))
    return Skeleton(tuple(joints))


def test_another_skeleton_is_refused_saying_how_it_differs(evaluated, tmp_path):
    plan, _ = evaluated
    ref, pred = _folders(tmp_path)
    shutil.copy2(plan.output("gt", STEM), ref / f"{STEM}.bvh")
    motion = read_bvh(plan.output("full", STEM))
    other = replace(motion, skeleton=_reparented(motion.skeleton, "RightArm", "Spine3"))
    write_bvh(pred / f"{STEM}.bvh", other)
    with pytest.raises(InputError, match=r"another skeleton.*RightArm hangs below Spine3"):
        ev.score_folders(ref, [pred], params=FAST)
    joints = list(motion.skeleton.joints)
    k = motion.skeleton.names.index("LeftForeArm")
    joints[k] = replace(joints[k], name="LeftElbow")
    write_bvh(pred / f"{STEM}.bvh", replace(motion, skeleton=Skeleton(tuple(joints))))
    with pytest.raises(InputError, match=r"lacks joint\(s\) LeftForeArm"):
        ev.score_folders(ref, [pred], params=FAST)


def test_reference_bones_compare_motion_and_own_bones_compare_bodies(evaluated, tmp_path):
    plan, _ = evaluated
    ref, pred = tmp_path / "ref", tmp_path / "big"
    ref.mkdir()
    pred.mkdir()
    shutil.copy2(plan.output("gt", STEM), ref / f"{STEM}.bvh")
    motion = read_bvh(plan.output("gt", STEM))
    bigger = tuple(
        replace(j, offset=tuple(1.1 * v for v in j.offset)) for j in motion.skeleton.joints
    )
    write_bvh(pred / f"{STEM}.bvh", replace(motion, skeleton=Skeleton(bigger)))
    ex = tmp_path / "fgd.h5"
    same = ev.score_folders(ref, [pred], extractor=ex, params=FAST).systems["big"]
    assert (same["hellinger"], same["fgd_feature"], same["fgd_raw"]) == (0.0, 0.0, 0.0)
    own = ev.score_folders(ref, [pred], extractor=ex, params=replace(FAST, bones="own"))
    assert own.systems["big"]["fgd_raw"] > 0 and own.systems["big"]["hellinger"] > 0


def test_plan_refuses_another_corpus_an_empty_split_and_unknown_systems(
    demo_corpus: Path, demo_db: Path, tmp_path: Path
):
    # the same corpus with one take fewer is not the corpus the database was built from
    partial = tmp_path / "partial"
    for f in sorted(demo_corpus.rglob("*")):
        if f.is_file() and "_0_16_16" not in f.name:
            dest = partial / f.relative_to(demo_corpus)
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.symlink_to(f)
    with pytest.raises(CorpusError, match="is not the corpus"):
        ev.plan_evaluation(demo_db, partial, out_dir=tmp_path / "o")
    # a database whose test take was relabelled: its test split is empty
    db = tmp_path / "no_test.h5"
    shutil.copy2(demo_db, db)
    with h5py.File(db, "a") as h5:
        split = [s.decode() for s in h5["takes/split"][()]]
        h5["takes/split"][...] = np.array(
            ["val" if s == "test" else s for s in split], dtype=h5py.string_dtype()
        )
    with pytest.raises(CorpusError, match=r"test split of the database has no takes.*test 0"):
        ev.plan_evaluation(db, demo_corpus, out_dir=tmp_path / "o")
    with pytest.raises(InputError, match="unknown system"):
        ev.plan_evaluation(demo_db, demo_corpus, systems=("full", "knn"), out_dir=tmp_path / "o")


def test_random_baseline_is_seeded_database_continuations(demo_db: Path):
    with open_database(demo_db) as db:
        a, starts = ev.random_codes(db, n_codes=30, rng=np.random.default_rng(5))
        b, _ = ev.random_codes(db, n_codes=30, rng=np.random.default_rng(5))
        c, _ = ev.random_codes(db, n_codes=30, rng=np.random.default_rng(6))
        assert len(a) == 30 and np.array_equal(a, b) and not np.array_equal(a, c)
        assert len(starts) == -(-30 // ev.RANDOM_SEGMENT_CODES)
        for k, p in enumerate(starts):
            assert p in set(db.candidates.tolist())
            seg = a[k * ev.RANDOM_SEGMENT_CODES : (k + 1) * ev.RANDOM_SEGMENT_CODES]
            assert np.array_equal(seg, db.codes[p : p + len(seg)])
            assert db.code_take[p] == db.code_take[p + ev.RANDOM_SEGMENT_CODES - 1]
    assert FRAMES_PER_CODE == 8


def test_extractor_round_trip_gives_the_same_features(tmp_path, rng):
    t = np.linspace(0, 20, 600)[:, None, None]
    positions = [np.sin(t * rng.uniform(0.5, 2.0, (1, 15, 3))) * 10 for _ in range(2)]
    ex = ev.train_extractor(
        positions, params=replace(FAST, fgd_epochs=1), fingerprint="f", source="s"
    )
    path = ev.save_extractor(tmp_path / "x.h5", ex)
    back = ev.load_extractor(path)
    clips = np.random.default_rng(0).normal(size=(5, 60 * 45))
    assert np.array_equal(ex.embed(clips), back.embed(clips))
    assert back.params == ex.params and np.array_equal(back.mean_speed, ex.mean_speed)
    (tmp_path / "bad.h5").write_bytes(b"not hdf5")
    with pytest.raises(InputError, match="FGD extractor"):
        ev.load_extractor(tmp_path / "bad.h5")


def test_other_frame_rates_are_resampled_to_the_reference_rate(evaluated, tmp_path):
    plan, _ = evaluated
    ref, pred = tmp_path / "ref", tmp_path / "half"
    ref.mkdir()
    pred.mkdir()
    shutil.copy2(plan.output("gt", STEM), ref / f"{STEM}.bvh")
    motion = read_bvh(plan.output("full", STEM))
    write_bvh(pred / f"{STEM}.bvh", motion.with_values(motion.values[::2], frame_time=1 / 30))
    s = ev.score_folders(ref, [pred], params=FAST).systems["half"]
    assert s["frames"] == plan.takes[0].n_frames  # 30 fps read back at 60 fps: every frame
    assert s["reference_frames_cut"] == 0 and s["fgd_raw"] > 0


def test_summary_of_seeded_runs_gives_mean_std_and_wins(evaluated, tmp_path):
    plan, _ = evaluated
    data = json.loads((Path(plan.out_dir) / "results.json").read_text())
    runs = []
    for k, (full_fgd, random_fgd) in enumerate([(1.0, 2.0), (3.0, 2.0), (2.0, 2.0)]):
        run = json.loads(json.dumps(data))
        run["systems"]["full"]["fgd_feature"] = full_fgd
        run["systems"]["random"]["fgd_feature"] = random_fgd
        folder = tmp_path / f"seed{k}"
        folder.mkdir()
        (folder / "results.json").write_text(json.dumps(run))
        runs.append(folder)
    summary = ev.summarize_runs(runs)
    full = summary["systems"]["full"]["fgd_feature"]
    assert full["values"] == [1.0, 3.0, 2.0]
    assert full["mean"] == pytest.approx(2.0) and full["std"] == pytest.approx(1.0)
    assert summary["wins"]["fgd_feature"] == [1, 3]  # lower is better; a tie is no win
    assert summary["wins"]["hellinger"][1] == 3
    assert summary["systems"]["gt"]["hellinger"]["mean"] == 0.0
    lines = ev.format_summary(summary)
    assert lines[0].startswith("mean ± std over 3 runs")
    assert "FGD feature↓ 1/3" in lines[-1]
    # runs scored another way are not averaged together
    other = json.loads(json.dumps(data))
    other["parameters"]["sigma"] = 0.1
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(InputError, match="different parameters"):
        ev.summarize_runs([runs[0], tmp_path / "other.json"])
    with pytest.raises(InputError, match="cannot read"):
        ev.summarize_runs([tmp_path / "missing"])
