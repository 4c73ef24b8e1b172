"""Model weights in HDF5: exact round trips, plain arrays, and clear errors on damaged groups."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch

from qpg_cli.errors import DatabaseError
from qpg_cli.models.pae import PhaseAutoencoder, compute_phase
from qpg_cli.models.vqvae import GestureVQVAE, encode_sequence
from qpg_cli.models.weights import load_module, save_module


def trained_vqvae(rng: np.random.Generator) -> GestureVQVAE:
    """A small VQ-VAE after two training steps, so weights and EMA buffers are non-trivial."""
    torch.manual_seed(0)
    model = GestureVQVAE(width=16, depth=1, codebook_size=8)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(2):
        x = torch.from_numpy(rng.standard_normal((4, 32, 135)).astype(np.float32))
        _, _, losses = model(x)
        optimiser.zero_grad()
        losses["total"].backward()
        optimiser.step()
    return model.eval()


def trained_pae(rng: np.random.Generator) -> PhaseAutoencoder:
    """A small PAE after one training step, so BatchNorm statistics are non-trivial."""
    torch.manual_seed(0)
    model = PhaseAutoencoder(channels=18, phases=3, window=21)
    x = torch.from_numpy(rng.standard_normal((8, 18, 21)).astype(np.float32))
    recon, _ = model(x)
    ((recon - x) ** 2).mean().backward()
    torch.optim.AdamW(model.parameters(), lr=1e-3).step()
    return model.eval()


def test_vqvae_round_trip_is_exact(tmp_path, rng):
    model = trained_vqvae(rng)
    path = tmp_path / "w.h5"
    with h5py.File(path, "w") as f:
        save_module(f.create_group("vqvae"), model, config=model.config)
    with h5py.File(path, "r") as f:
        group = f["vqvae"]
        assert json.loads(group.attrs["config"]) == model.config
        assert group.attrs["class"] == "GestureVQVAE"
        assert group["quantizer.ema_sum"].dtype == np.float32
        assert group["quantizer.initialised"].dtype == np.int64
        assert set(group) == set(model.state_dict())
        loaded = load_module(group, GestureVQVAE)
    assert isinstance(loaded, GestureVQVAE) and not loaded.training
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    x = rng.standard_normal((200, 135)).astype(np.float32)
    np.testing.assert_array_equal(encode_sequence(loaded, x), encode_sequence(model, x))
    batch = torch.from_numpy(x[:64][None])
    with torch.no_grad():
        assert torch.equal(loaded(batch)[0], model(batch)[0])


def test_saved_ema_state_resumes_training_exactly(tmp_path, rng):
    model = trained_vqvae(rng)
    with h5py.File(tmp_path / "w.h5", "w") as f:
        save_module(f.create_group("m"), model, config=model.config)
    with h5py.File(tmp_path / "w.h5", "r") as f:
        loaded = load_module(f["m"], GestureVQVAE)
    x = torch.from_numpy(rng.standard_normal((4, 32, 135)).astype(np.float32))
    for m in (model, loaded):
        m.train()
        torch.manual_seed(1)
        with torch.no_grad():
            m(x)  # one training-mode step: EMA update and restarts
    for key, value in model.quantizer.state_dict().items():
        assert torch.equal(loaded.quantizer.state_dict()[key], value), key


def test_pae_round_trip_keeps_batchnorm_state(tmp_path, rng):
    model = trained_pae(rng)
    with h5py.File(tmp_path / "w.h5", "w") as f:
        save_module(f.create_group("pae"), model, config=model.config)
    with h5py.File(tmp_path / "w.h5", "r") as f:
        assert f["pae"]["norm1.num_batches_tracked"].dtype == np.int64
        loaded = load_module(f["pae"], PhaseAutoencoder)
    assert int(loaded.norm1.num_batches_tracked) == 1
    x = rng.standard_normal((90, 18)).astype(np.float32)
    a, b = compute_phase(model, x), compute_phase(loaded, x)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])


def test_same_weights_give_the_same_bytes(tmp_path, rng):
    model = trained_pae(rng)
    blobs = []
    for name in ("a.h5", "b.h5"):
        with h5py.File(tmp_path / name, "w") as f:
            save_module(f.create_group("pae"), model, config=model.config)
        blobs.append((tmp_path / name).read_bytes())
    assert blobs[0] == blobs[1]


@pytest.fixture
def saved(tmp_path, rng):
    """A file holding a small saved PAE under 'models/pae', open for editing."""
    model = trained_pae(rng)
    path = tmp_path / "db.h5"
    with h5py.File(path, "w") as f:
        save_module(f.create_group("models/pae"), model, config=model.config)
    return path


def _damage_missing(group):
    del group["conv2.weight"]


def _damage_shape(group):
    del group["deconv2.bias"]
    group["deconv2.bias"] = np.zeros(4, dtype=np.float32)


def _damage_extra(group):
    group["conv9.weight"] = np.zeros(3, dtype=np.float32)


def _damage_nan(group):
    group["conv1.bias"][0] = np.nan


def _damage_config(group):
    group.attrs["config"] = json.dumps({"channels": 18, "bogus": 1})


def _damage_class(group):
    group.attrs["class"] = "GestureVQVAE"


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (_damage_missing, "lacks the weights 'conv2.weight'"),
        (_damage_shape, r"'deconv2.bias' have shape \(4,\), expected \(18,\)"),
        (_damage_extra, "unexpected weights 'conv9.weight'"),
        (_damage_nan, "non-finite"),
        (_damage_config, "invalid model configuration"),
        (_damage_class, "holds a GestureVQVAE, expected a PhaseAutoencoder"),
    ],
)
def test_damaged_group_raises_database_error(saved, damage, message):
    with h5py.File(saved, "r+") as f:
        damage(f["models/pae"])
    with h5py.File(saved, "r") as f, pytest.raises(DatabaseError, match=message) as info:
        load_module(f["models/pae"], PhaseAutoencoder)
    assert str(saved) in str(info.value) and "/models/pae" in str(info.value)
    assert "\n" not in str(info.value)


def test_group_without_config_raises_database_error(tmp_path):
    with h5py.File(tmp_path / "x.h5", "w") as f:
        group = f.create_group("empty")
        with pytest.raises(DatabaseError, match="no model configuration"):
            load_module(group, GestureVQVAE)
