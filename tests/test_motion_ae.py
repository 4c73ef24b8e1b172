"""The FGD motion autoencoder: shapes, training, determinism, eval-mode features."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from qpg_cli.errors import InputError
from qpg_cli.models.motion_ae import MotionAE, embed_windows, motion_ae_loss, train_motion_ae


@pytest.fixture(autouse=True)
def _one_thread():
    """These models are tiny: one thread is faster than two and immune to busy cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _smooth_windows(rng, n, length, dim):
    """z-scored-looking clips: random sinusoids per dimension, so there is structure to learn."""
    t = np.arange(length)[None, :, None] / length
    freq = rng.uniform(0.5, 2.0, size=(n, 1, dim))
    phase = rng.uniform(0, 2 * np.pi, size=(n, 1, dim))
    amp = rng.uniform(0.5, 1.5, size=(n, 1, dim))
    return (amp * np.sin(2 * np.pi * freq * t + phase)).astype(np.float32)


@pytest.mark.parametrize(
    ("length", "flat"), [(12, 32), (30, 320), (34, 384), (60, 800), (120, 1760)]
)
def test_shapes_for_several_clip_lengths(length, flat):
    model = MotionAE(dim=9, length=length, latent=16).eval()
    assert model.encoder_mlp[0].in_features == flat  # 32·(⌊(L − 8)/2⌋ − 1)
    x = torch.zeros(3, length, 9)
    with torch.no_grad():
        assert model.encode(x).shape == (3, 16)
        assert model(x).shape == (3, length, 9)
    with pytest.raises(ValueError, match="at least 12"):
        MotionAE(dim=9, length=11)


def test_config_is_json_and_rebuilds_the_model():
    model = MotionAE(dim=45, length=60, latent=32, fix_leaky=False)
    config = json.loads(json.dumps(model.config))
    clone = MotionAE(**config)
    assert config == {"dim": 45, "length": 60, "latent": 32, "fix_leaky": False}
    assert [p.shape for p in clone.state_dict().values()] == [
        p.shape for p in model.state_dict().values()
    ]


def test_weights_round_trip_as_plain_arrays(rng, tmp_path):
    import h5py

    from qpg_cli.models.weights import load_module, save_module

    windows = _smooth_windows(rng, 24, 16, 6)
    model, _ = train_motion_ae(windows, epochs=1, batch_size=8, seed=0)
    with h5py.File(tmp_path / "fgd.h5", "w") as f:
        save_module(f.create_group("fgd"), model, config=model.config)
    with h5py.File(tmp_path / "fgd.h5", "r") as f:
        loaded = load_module(f["fgd"], MotionAE)
    np.testing.assert_array_equal(embed_windows(loaded, windows), embed_windows(model, windows))


def test_reference_quirk_makes_the_mlp_head_linear():
    # fix_leaky=False reproduces nn.LeakyReLU(True): slope 1, so the head is a linear map
    # (in eval mode, where BatchNorm is affine).
    quirk = MotionAE(dim=3, length=12, fix_leaky=False).eval()
    fixed = MotionAE(dim=3, length=12).eval()
    torch.manual_seed(0)
    h = torch.randn(4, 32)
    for model, linear in ((quirk, True), (fixed, False)):
        f = model.encoder_mlp
        with torch.no_grad():
            lhs = f(h[:2] + h[2:]) - f(torch.zeros(2, 32))
            rhs = (f(h[:2]) - f(torch.zeros(2, 32))) + (f(h[2:]) - f(torch.zeros(2, 32)))
        assert torch.allclose(lhs, rhs, atol=1e-5) is linear


def test_training_reduces_reconstruction_loss(rng):
    windows = _smooth_windows(rng, 96, 16, 6)
    untrained, _ = train_motion_ae(windows, epochs=1, batch_size=32, lr=1e-12, seed=1)
    model, history = train_motion_ae(windows, epochs=40, batch_size=32, lr=2e-3, seed=1)
    assert len(history["loss"]) == 40
    assert history["loss"][-1] < 0.6 * history["loss"][0]
    x = torch.from_numpy(windows)
    assert not model.training
    with torch.no_grad():
        before = float(motion_ae_loss(untrained(x), x))
        after = float(motion_ae_loss(model(x), x))
        trivial = float(motion_ae_loss(torch.zeros_like(x), x))  # reconstructing all zeros
    assert after < 0.6 * before
    assert after < 0.6 * trivial


def test_training_is_deterministic_for_a_seed(rng):
    windows = _smooth_windows(rng, 40, 14, 3)
    before = torch.random.get_rng_state()
    a, ha = train_motion_ae(windows, epochs=2, batch_size=16, seed=7)
    assert torch.equal(torch.random.get_rng_state(), before)  # global state left alone
    b, hb = train_motion_ae(windows, epochs=2, batch_size=16, seed=7)
    c, _ = train_motion_ae(windows, epochs=2, batch_size=16, seed=8)
    assert ha == hb
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(pa, pb), name
    np.testing.assert_array_equal(embed_windows(a, windows), embed_windows(b, windows))
    assert not np.array_equal(embed_windows(a, windows), embed_windows(c, windows))


def test_eval_embeddings_do_not_depend_on_batch_composition(rng):
    windows = _smooth_windows(rng, 41, 20, 6)  # the last batch of 16 is 9 clips
    model, _ = train_motion_ae(windows, epochs=2, batch_size=16, seed=0)
    model.train()  # embed_windows must switch to eval itself, and switch back
    full = embed_windows(model, windows, batch_size=64)
    assert model.training
    assert full.shape == (41, 32) and full.dtype == np.float64
    one_by_one = np.concatenate([embed_windows(model, windows[i : i + 1]) for i in range(41)])
    np.testing.assert_allclose(one_by_one, full, rtol=1e-5, atol=1e-5)
    others = np.concatenate([windows[5:6], _smooth_windows(rng, 7, 20, 6)])
    np.testing.assert_allclose(embed_windows(model, others)[0], full[5], rtol=1e-5, atol=1e-5)
    assert embed_windows(model, windows[:0]).shape == (0, 32)


def test_bad_training_input(rng):
    with pytest.raises(InputError, match="at least 2"):
        train_motion_ae(_smooth_windows(rng, 1, 16, 3), epochs=1)
    bad = _smooth_windows(rng, 4, 16, 3)
    bad[1, 2, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        train_motion_ae(bad, epochs=1)
    model = MotionAE(dim=3, length=16)
    with pytest.raises(ValueError, match="do not fit"):
        embed_windows(model, _smooth_windows(rng, 2, 20, 3))
