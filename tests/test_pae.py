"""Phase autoencoder: shapes, the FFT convolution, velocity windows, training, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from qpg_cli.models.pae import (
    PhaseAutoencoder,
    SpectralConv1d,
    compute_phase,
    pae_macs_per_frame,
    train_pae,
    velocity_windows,
)

HZ = 1.5


def sine_take(rng: np.random.Generator, frames: int, channels: int = 27) -> np.ndarray:
    """Every channel sin(2π·1.5·t) with its own amplitude (one shared phase), slight noise."""
    t = np.arange(frames) / 60.0
    amp = rng.uniform(0.2, 1.0, channels)
    wave = np.sin(2 * np.pi * HZ * t + rng.uniform(0, 2 * np.pi))
    noise = 0.01 * rng.standard_normal((frames, channels))
    return (amp * wave[:, None] + noise).astype(np.float32)


@pytest.mark.parametrize("window", [16, 17, 61, 240])
def test_shapes_odd_and_even_windows(rng, window):
    torch.manual_seed(0)
    model = PhaseAutoencoder(channels=18, phases=3, window=window)
    x = torch.from_numpy(rng.standard_normal((5, 18, window)).astype(np.float32))
    recon, params = model(x)
    assert recon.shape == x.shape
    assert set(params) == {"phase", "frequency", "amplitude", "offset"}
    for value in params.values():
        assert value.shape == (5, 3) and torch.isfinite(value).all()
    assert float(params["phase"].detach().abs().max()) <= 0.5
    nyquist = 30.0 * (window // 2) / (window / 2)
    frequency = params["frequency"].detach()
    assert float(frequency.min()) > 0 and float(frequency.max()) <= nyquist
    with pytest.raises(ValueError, match="windows"):
        model(x[:, :, :-1])


def test_default_model_matches_the_reference_size():
    model = PhaseAutoencoder()
    assert model.config["hidden"] == 15
    n = sum(p.numel() for p in model.parameters())
    assert round(n / 1e6, 2) == 1.03  # ≈1.0 M parameters (docs/method.md §5.2)


@pytest.mark.parametrize(
    ("c_in", "c_out", "kernel", "length", "pad"),
    [(135, 15, 240, 240, 120), (15, 8, 240, 241, 119), (6, 5, 61, 61, 30), (4, 3, 7, 30, 3)],
)
def test_spectral_conv_equals_direct_conv(rng, c_in, c_out, kernel, length, pad):
    torch.manual_seed(0)
    conv = SpectralConv1d(c_in, c_out, kernel, padding=pad)
    x = torch.from_numpy(rng.standard_normal((2, c_in, length)).astype(np.float32))
    x.requires_grad_()
    got = conv(x)
    ref = F.conv1d(x, conv.weight, conv.bias, padding=pad)
    assert got.shape == ref.shape
    scale = float(ref.detach().abs().max())
    assert float((got - ref).detach().abs().max()) < 1e-5 * scale
    g_got = torch.autograd.grad(got.square().sum(), (x, conv.weight))
    g_ref = torch.autograd.grad(ref.square().sum(), (x, conv.weight))
    for a, b in zip(g_got, g_ref, strict=True):
        assert float((a - b).abs().max()) < 1e-4 * float(b.abs().max())


def test_velocity_windows_layout(rng):
    x = rng.standard_normal((20, 4)).astype(np.float32)
    w = velocity_windows(x, window=7)
    assert w.shape == (20, 4, 7) and w.dtype == np.float32
    v = np.diff(x, axis=0)
    # Frame i sits at index window // 2 and holds x_i - x_{i-1}; the first frame's velocity is 0.
    np.testing.assert_allclose(w[10, :, 3], v[9])
    np.testing.assert_array_equal(w[0, :, 3], 0.0)
    np.testing.assert_allclose(w[10, :, 4], v[10])
    # Zero outside the take.
    np.testing.assert_array_equal(w[0, :, :3], 0.0)
    np.testing.assert_array_equal(w[19, :, 4:], 0.0)
    np.testing.assert_allclose(w[1, :, 3], v[0])
    even = velocity_windows(x, window=6, centers=[5, 12])
    assert even.shape == (2, 4, 6)
    np.testing.assert_allclose(even[1, :, 3], v[11])
    np.testing.assert_allclose(even[1, :, 0], v[8])
    with pytest.raises(ValueError, match="centres"):
        velocity_windows(x, window=7, centers=[20])


def test_macs_per_frame_follow_the_layers():
    assert pae_macs_per_frame() == 124_041_840  # window 240: ~1.2e8, as the reference
    for window in (61, 120, 121, 240):
        model = PhaseAutoencoder(window=window)
        expected = 0
        for conv, length_in in ((model.conv1, window), (model.conv2, None)):
            length_in = length_in or window + 1 - window % 2
            length_out = length_in + 2 * conv.padding[0] - window + 1
            expected += conv.weight.numel() * length_out
        expected += sum(fc.weight.numel() for fc in model.phase_fc)
        assert pae_macs_per_frame(window=window) == expected
    assert pae_macs_per_frame(window=61) < pae_macs_per_frame(window=240) / 15


def test_training_recovers_frequency_and_phase_advances(rng):
    train = [sine_take(rng, 600) for _ in range(4)]
    val = [sine_take(rng, 300)]
    model, history = train_pae(
        train, val, window=240, phases=2, lr=1e-3, batch_size=32, epochs=8, stride=4, seed=0
    )
    assert history[0]["val_loss"] > 2 * min(h["val_loss"] for h in history)
    best = int(np.argmin([h["val_loss"] for h in history]))
    assert [h["best"] for h in history] == [i == best for i in range(len(history))]
    take = sine_take(rng, 600)
    out = compute_phase(model, take, batch_size=100)
    assert set(out) == {"phase", "frequency", "amplitude", "offset"}
    assert all(v.shape == (600, 2) and v.dtype == np.float32 for v in out.values())
    inner = slice(120, 600 - 120)  # windows wholly inside the take
    for channel in range(2):
        frequency = np.median(out["frequency"][inner, channel])
        assert frequency == pytest.approx(HZ, rel=0.15)
        step = np.diff(out["phase"][inner, channel])
        step = (step + 0.5) % 1.0 - 0.5  # phase change per frame, mod 1
        # Monotonic at the motion's rate; the direction is the channel's own (see compute_phase).
        direction = np.sign(np.median(step))
        assert (step * direction > 0).mean() > 0.95
        assert abs(step.mean()) == pytest.approx(HZ / 60.0, rel=0.05)
    phase = out["phase"]
    assert phase.min() > -0.5 and phase.max() <= 0.5


def test_training_is_deterministic(rng):
    takes = [rng.standard_normal((150, 9)).astype(np.float32) for _ in range(2)]
    kwargs = {"window": 31, "phases": 2, "batch_size": 16, "epochs": 2, "stride": 3}
    a, hist_a = train_pae(takes, None, seed=5, **kwargs)
    b, hist_b = train_pae(takes, None, seed=5, **kwargs)
    c, _ = train_pae(takes, None, seed=6, **kwargs)
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key
    assert not torch.equal(a.conv1.weight, c.conv1.weight)
    assert [h["loss"] for h in hist_a] == [h["loss"] for h in hist_b]
    assert [h["best"] for h in hist_a] == [False, True]
    assert all(h["val_loss"] is None and "no validation" in h["selection"] for h in hist_a)
    pa, pb = compute_phase(a, takes[0]), compute_phase(b, takes[0])
    for key in pa:
        np.testing.assert_array_equal(pa[key], pb[key])


def test_compute_phase_batches_do_not_change_results(rng):
    torch.manual_seed(0)
    model = PhaseAutoencoder(channels=9, phases=4, window=25).eval()
    x = rng.standard_normal((203, 9)).astype(np.float32)
    small, whole = compute_phase(model, x, batch_size=7), compute_phase(model, x, batch_size=1000)
    for key in small:
        assert small[key].shape == (203, 4)
        np.testing.assert_allclose(small[key], whole[key], rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        _, params = model.encode(torch.from_numpy(velocity_windows(x, window=25, centers=[100])))
    np.testing.assert_allclose(whole["amplitude"][100], params["amplitude"][0], rtol=1e-5)
    assert model.training is False
