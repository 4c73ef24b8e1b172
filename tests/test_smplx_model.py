"""SMPL-X joints and the user's model file: rest joints from numeric keys only, never unpickled,
one-line errors saying where BEAT2 users get the model."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from qpg_cli.errors import SmplxModelError
from qpg_cli.smplx.joints import JOINT_NAMES, NUM_JOINTS, PARENTS, depth_first_order
from qpg_cli.smplx.model import MODEL_FILE_NAME, bone_offsets, load_smplx_model
from smplx_helpers import Trap, rest_joints, write_model


def test_the_55_joints_and_parents_are_the_specs():
    assert NUM_JOINTS == 55
    spec = {
        0: ("pelvis", -1),
        3: ("spine1", 0),
        12: ("neck", 9),
        13: ("left_collar", 9),
        15: ("head", 12),
        16: ("left_shoulder", 13),
        21: ("right_wrist", 19),
        22: ("jaw", 15),
        23: ("left_eye_smplhf", 15),
        24: ("right_eye_smplhf", 15),
        25: ("left_index1", 20),
        27: ("left_index3", 26),
        37: ("left_thumb1", 20),
        40: ("right_index1", 21),
        54: ("right_thumb3", 53),
    }
    for index, (name, parent) in spec.items():
        assert (JOINT_NAMES[index], PARENTS[index]) == (name, parent)
    order = depth_first_order()
    assert sorted(order) == list(range(NUM_JOINTS))
    position = {j: k for k, j in enumerate(order)}
    assert all(position[int(PARENTS[j])] < position[j] for j in range(1, NUM_JOINTS))


def test_rest_joints_follow_the_model_formula(tmp_path, rng):
    path = write_model(tmp_path / MODEL_FILE_NAME)
    model = load_smplx_model(path)
    np.testing.assert_allclose(model.rest_joints(), rest_joints(), atol=1e-12)
    betas = rng.normal(size=300)
    with np.load(path, allow_pickle=False) as z:  # only numeric keys are touched here too
        vertices = z["v_template"] + z["shapedirs"][:, :, :300] @ betas
        expected = z["J_regressor"] @ vertices
    np.testing.assert_allclose(model.rest_joints(betas), expected, atol=1e-12)
    assert np.abs(expected - rest_joints()).max() > 1e-3  # the shape moves the joints
    offsets = bone_offsets(expected)
    np.testing.assert_allclose(offsets[0], expected[0])
    np.testing.assert_allclose(offsets[20], expected[20] - expected[18])  # wrist from elbow


def test_betas_length_short_long_and_300_component_models(tmp_path, rng):
    path400 = write_model(tmp_path / "m400.npz", components=400)
    model = load_smplx_model(path400)
    betas = rng.normal(size=300)
    short = model.rest_joints(betas[:10])
    np.testing.assert_allclose(short, model.rest_joints(np.r_[betas[:10], np.zeros(290)]))
    # components past 300 are expression components: longer betas ignore them
    np.testing.assert_allclose(
        model.rest_joints(np.r_[betas, 5.0 * np.ones(100)]), model.rest_joints(betas)
    )
    assert model.num_betas == 300
    # a file with exactly the 300 shape components gives the same joints
    with np.load(path400, allow_pickle=False) as z:
        shape_only = z["shapedirs"][:, :, :300]
    model300 = load_smplx_model(write_model(tmp_path / "m300.npz", shapedirs=shape_only))
    np.testing.assert_allclose(model300.rest_joints(betas), model.rest_joints(betas), atol=1e-12)


def test_object_arrays_are_never_unpickled(tmp_path, monkeypatch):
    path = write_model(tmp_path / MODEL_FILE_NAME, objects=True)
    with np.load(path, allow_pickle=False) as z:
        assert {"joint2num", "part2num"} <= set(z.files)
    Trap.unpickled.clear()
    calls = []
    real_load = pickle.load
    monkeypatch.setattr(pickle, "load", lambda *a, **k: calls.append(1) or real_load(*a, **k))
    model = load_smplx_model(path)
    assert Trap.unpickled == [] and calls == []
    assert model.rest_joints().shape == (55, 3)
    # the trap works: unpickling the object key would have been seen
    with np.load(path, allow_pickle=True) as z:
        z["part2num"]
    assert Trap.unpickled == ["unpickled"]
    Trap.unpickled.clear()


def test_a_folder_holding_the_model_is_accepted(tmp_path):
    write_model(tmp_path / MODEL_FILE_NAME)
    assert load_smplx_model(tmp_path).path == tmp_path / MODEL_FILE_NAME


def _pickle_file(path: Path) -> Path:
    with open(path, "wb") as fh:
        pickle.dump({"v_template": np.zeros((3, 3)), "trap": Trap()}, fh, protocol=2)
    return path


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (lambda d: d / "absent.npz", "does not exist"),
        (lambda d: _pickle_file(d / "SMPLX_NEUTRAL.pkl"), "Python pickle"),
        (lambda d: (d / "m.npz").write_text("hello") and d / "m.npz", "not an npz"),
        (lambda d: write_model(d / "m.npz", drop=("J_regressor",)), "no 'J_regressor'"),
        (lambda d: write_model(d / "m.npz", components=20), "20 shape components"),
        (
            lambda d: write_model(d / "m.npz", kintree_table=np.zeros((2, 52), np.int64)),
            "52 joints",
        ),
        (
            lambda d: write_model(d / "m.npz", J_regressor=np.array([Trap()], dtype=object)),
            "Python objects",
        ),
        (
            lambda d: write_model(d / "m.npz", v_template=np.full((165, 3), np.nan)),
            "non-finite",
        ),
        (lambda d: d, "without SMPLX_NEUTRAL_2020.npz"),
    ],
)
def test_an_unusable_model_is_one_line_saying_where_to_get_it(tmp_path, make, expected):
    Trap.unpickled.clear()
    path = make(tmp_path)
    with pytest.raises(SmplxModelError) as info:
        load_smplx_model(path)
    message = str(info.value)
    assert expected in message
    assert "\n" not in message and str(path) in message
    assert Trap.unpickled == []
    if expected not in ("non-finite",):
        assert "SMPLX_NEUTRAL_2020.npz" in message and "smpl-x.is.tue.mpg.de" in message


def test_no_model_given_says_what_it_is_and_where_to_get_it():
    with pytest.raises(SmplxModelError) as info:
        load_smplx_model(None)
    message = str(info.value)
    assert "SMPLX_NEUTRAL_2020.npz" in message and "--smplx-model" in message
    assert "smpl-x.is.tue.mpg.de" in message
