"""BEAT2 motion files: every take validated with one line naming it, written with the dataset's
keys, dtypes and shapes."""

from __future__ import annotations

import numpy as np
import pytest

from qpg_cli.errors import Beat2Error
from qpg_cli.smplx.beat2_npz import Beat2Motion, read_beat2_npz, write_beat2_npz
from smplx_helpers import Trap, random_take, write_take


def _real(samples):
    path = samples / "beat2" / "2_scott_0_1_1.npz"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return path


def test_the_real_take_reads_as_the_dataset_stores_it(samples):
    take = read_beat2_npz(_real(samples))
    assert take.num_frames == 1906 and take.duration == pytest.approx(63.533, abs=1e-3)
    assert take.poses.dtype == np.float32 and take.poses.shape == (1906, 165)
    assert take.trans.dtype == np.float64 and take.trans.shape == (1906, 3)
    assert take.betas.dtype == np.float32 and take.betas.shape == (300,)
    assert take.expressions is not None and take.expressions.shape == (1906, 100)
    assert (take.model, take.gender) == ("smplx2020", "neutral")


def test_writing_gives_the_real_files_keys_dtypes_and_shapes(samples, tmp_path):
    source = _real(samples)
    out = write_beat2_npz(tmp_path / "copy.npz", read_beat2_npz(source))
    with np.load(source, allow_pickle=False) as real, np.load(out, allow_pickle=False) as ours:
        assert ours.files == real.files  # the same seven keys in the same order
        for key in real.files:
            assert (ours[key].dtype, ours[key].shape) == (real[key].dtype, real[key].shape), key
            np.testing.assert_array_equal(ours[key], real[key])
    assert [p.name for p in tmp_path.iterdir()] == ["copy.npz"]  # no temporary left


def test_a_take_without_the_optional_keys_is_written_complete(tmp_path, rng):
    arrays = random_take(rng, frames=12)
    for key in ("expressions", "model", "gender"):
        del arrays[key]
    arrays["betas"] = arrays["betas"][:10]
    take = read_beat2_npz(write_take(tmp_path / "short.npz", arrays))
    assert take.expressions is None
    out = write_beat2_npz(tmp_path / "full.npz", take)
    with np.load(out, allow_pickle=False) as z:
        assert z["expressions"].shape == (12, 100) and not z["expressions"].any()
        assert z["betas"].shape == (300,) and not z["betas"][10:].any()
        np.testing.assert_array_equal(z["betas"][:10], arrays["betas"])
        assert str(z["model"]) == "smplx2020" and int(z["mocap_frame_rate"]) == 30


def _with(**changes):
    def make(arrays):
        for key, value in changes.items():
            if value is None:
                del arrays[key]
            else:
                arrays[key] = value(arrays) if callable(value) else value
        return arrays

    return make


def _nan_at(key, frame):
    def change(arrays):
        a = arrays[key].copy()
        a[frame, 0] = np.nan
        return a

    return change


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (_with(poses=None), "lacks poses"),
        (_with(mocap_frame_rate=None), "lacks mocap_frame_rate"),
        (
            _with(poses=lambda a: a["poses"][:, :156]),
            "poses has shape (45, 156), expected (T, 165)",
        ),
        (_with(trans=lambda a: a["trans"][:-1]), "trans has shape (44, 3), expected (45, 3)"),
        (_with(poses=lambda a: a["poses"].astype(np.int64)), "poses is int64"),
        (_with(poses=_nan_at("poses", 7)), "poses holds a non-finite value (frame 7)"),
        (_with(trans=lambda a: a["trans"] * np.inf), "trans holds a non-finite value"),
        (_with(mocap_frame_rate=np.array(60, np.int32)), "is at 60 fps; BEAT2 motion is 30 fps"),
        (_with(poses=np.zeros((0, 165), np.float32)), "no motion frame"),
        (_with(model=np.array(3)), "model is int64"),
        (_with(expressions=lambda a: a["expressions"][:3]), "expressions has shape (3, 100)"),
        (_with(betas=np.array([Trap()], dtype=object)), "holds Python objects"),
    ],
)
def test_a_bad_take_is_one_line_naming_it(tmp_path, rng, make, expected):
    Trap.unpickled.clear()
    path = write_take(tmp_path / "2_scott_0_1_1.npz", make(random_take(rng)))
    with pytest.raises(Beat2Error) as info:
        read_beat2_npz(path)
    message = str(info.value)
    assert message.startswith(str(path)) and "\n" not in message
    assert expected in message
    assert Trap.unpickled == []


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b"just text\n", "not an npz"),
        (b"\x80\x04\x95 pickled", "Python pickle"),
        (b"\x93NUMPY\x01\x00", "a single .npy array"),
    ],
)
def test_a_file_that_is_no_npz_is_one_line(tmp_path, content, expected):
    path = tmp_path / "take.npz"
    path.write_bytes(content)
    with pytest.raises(Beat2Error, match=expected):
        read_beat2_npz(path)


def test_a_truncated_npz_is_one_line(tmp_path, rng):
    whole = write_take(tmp_path / "whole.npz", random_take(rng)).read_bytes()
    path = tmp_path / "cut.npz"
    path.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(Beat2Error) as info:
        read_beat2_npz(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_a_missing_take_is_one_line(tmp_path):
    with pytest.raises(Beat2Error, match="does not exist"):
        read_beat2_npz(tmp_path / "absent.npz")


def test_writing_refuses_mismatched_arrays(tmp_path):
    bad = Beat2Motion(np.zeros((3, 165), np.float32), np.zeros((4, 3)), np.zeros(300, np.float32))
    with pytest.raises(ValueError, match="do not match"):
        write_beat2_npz(tmp_path / "bad.npz", bad)
    assert list(tmp_path.iterdir()) == []
