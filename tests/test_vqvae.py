"""Gesture VQ-VAE: shapes, EMA codebook invariants, training, determinism, whole-take coding."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from qpg_cli.build.presets import PRESETS
from qpg_cli.errors import CorpusError
from qpg_cli.models.vqvae import (
    EMACodebook,
    GestureVQVAE,
    code_signatures,
    decode_codes,
    encode_sequence,
    evaluate_vqvae,
    make_windows,
    rotation_error,
    tie_upsampling,
    train_vqvae,
)

FREQS = np.array([0.5, 0.9, 1.3, 2.1])  # Hz: a few oscillators shared by every synthetic take


def synthetic_take(
    rng: np.random.Generator, mix: np.ndarray, frames: int, *, noise: float = 0.02
) -> np.ndarray:
    """Smooth low-dimensional 'motion': random-phase oscillators mixed into 135 channels."""
    t = np.arange(frames)[:, None] / 60.0
    amp = rng.uniform(0.5, 1.5, len(FREQS))
    phase = rng.uniform(0, 2 * np.pi, len(FREQS))
    z = amp * np.sin(2 * np.pi * FREQS * t + phase)
    noise = noise * rng.standard_normal((frames, mix.shape[1]))
    return (z @ mix + noise).astype(np.float32)


def initialised_model(rng: np.random.Generator, **kwargs) -> GestureVQVAE:
    """A small untrained model whose codebook was filled by one training-mode call."""
    torch.manual_seed(0)
    model = GestureVQVAE(**kwargs)
    with torch.no_grad():
        model.train()
        model(torch.from_numpy(rng.standard_normal((4, 64, model.in_dim)).astype(np.float32)))
    return model.eval()


@pytest.mark.parametrize(("width", "depth", "downsample"), [(16, 1, 3), (32, 2, 3), (24, 3, 2)])
def test_shapes_frames_codes_frames(rng, width, depth, downsample):
    torch.manual_seed(0)
    model = GestureVQVAE(width=width, depth=depth, downsample=downsample, codebook_size=16)
    r = 2**downsample
    x = torch.from_numpy(rng.standard_normal((2, 8 * r, 135)).astype(np.float32))
    recon, indices, losses = model(x)
    assert recon.shape == x.shape
    assert indices.shape == (2, 8) and indices.dtype == torch.int64
    assert set(losses) == {"recon", "commit", "velocity", "acceleration", "jerk", "total"}
    assert all(torch.isfinite(v) for v in losses.values())
    model.eval()
    codes = model.encode(x)
    assert codes.shape == (2, 8)
    assert int(codes.min()) >= 0 and int(codes.max()) < 16
    assert model.decode(codes).shape == (2, 8 * r, 135)
    with pytest.raises(ValueError, match="multiple"):
        model(x[:, : 8 * r - 1])


def test_default_model_matches_the_reference_size():
    model = GestureVQVAE()
    n_enc = sum(p.numel() for p in model.encoder.parameters())
    n_dec = sum(p.numel() for p in model.decoder.parameters())
    assert round(n_enc / 1e6, 1) == 12.6 and round(n_dec / 1e6, 1) == 13.6
    assert model.quantizer.codebook.shape == (512, 512)
    assert model.encoder_reach() == (197, 204)  # a 402-frame receptive field (docs/method.md §2.1)


def test_encoder_reach_is_the_true_receptive_field():
    torch.manual_seed(0)
    model = GestureVQVAE(width=4, depth=2, codebook_size=4).double()
    x = torch.zeros(1, 800, 135, dtype=torch.float64, requires_grad=True)
    q = 50
    model.encoder(x.transpose(1, 2))[0, :, q].sum().backward()
    seen = torch.nonzero(x.grad[0].abs().sum(1)).flatten()
    r = model.frames_per_code
    assert (r * q - int(seen.min()), int(seen.max()) - r * q) == model.encoder_reach()
    z = torch.randn(1, 4, 100, dtype=torch.float64, requires_grad=True)
    frame = r * 50 + 3
    model.decoder(z)[0, :, frame].sum().backward()
    used = torch.nonzero(z.grad[0].abs().sum(0)).flatten()
    assert max(50 - int(used.min()), int(used.max()) - 50) <= model.decoder_reach()


# -- EMA codebook -------------------------------------------------------------------------------


def test_codebook_initialises_on_first_training_call(rng):
    torch.manual_seed(0)
    book = EMACodebook(codebook_size=8, code_dim=4)
    x = torch.from_numpy(rng.standard_normal((2, 4, 3)).astype(np.float32))  # 6 rows < 8 codes
    q, idx, commit = book(x)
    assert int(book.initialised) == 1
    assert q.shape == x.shape and idx.shape == (2, 3)
    assert int(idx.min()) >= 0 and int(idx.max()) < 8
    assert torch.isfinite(book.codebook).all() and float(book.codebook.abs().sum()) > 0
    assert float(commit) >= 0


def test_straight_through_gradient_reaches_the_encoder(rng):
    torch.manual_seed(0)
    book = EMACodebook(codebook_size=8, code_dim=4)
    x = torch.from_numpy(rng.standard_normal((2, 4, 16)).astype(np.float32)).requires_grad_()
    q, _, _ = book(x)
    (q * torch.arange(16.0)).sum().backward()
    assert torch.allclose(x.grad, torch.arange(16.0).expand(2, 4, 16))  # identity gradient

    model = GestureVQVAE(width=16, depth=1, codebook_size=8)
    xb = torch.from_numpy(rng.standard_normal((2, 32, 135)).astype(np.float32))
    _, _, losses = model(xb)
    losses["recon"].backward()  # no commitment term: only the straight-through path remains
    assert float(model.encoder.blocks[0][0].weight.grad.abs().sum()) > 0


def test_eval_mode_leaves_the_codebook_alone(rng):
    model = initialised_model(rng, width=16, depth=1, codebook_size=8)
    before = {k: v.clone() for k, v in model.quantizer.state_dict().items()}
    x = torch.from_numpy(3 * rng.standard_normal((4, 64, 135)).astype(np.float32))
    with torch.no_grad():
        model(x)
        model.encode(x)
    for key, value in model.quantizer.state_dict().items():
        assert torch.equal(value, before[key]), key


def test_ema_update_and_dead_code_restart():
    torch.manual_seed(0)
    mu = 0.99
    book = EMACodebook(codebook_size=4, code_dim=2, mu=mu)
    # Two live codes near the data, two far away.
    centres = torch.tensor([[0.0, 0.0], [5.0, 5.0], [1000.0, 1000.0], [-1000.0, 1000.0]])
    book.codebook.copy_(centres)
    book.ema_sum.copy_(centres * 2.0)
    book.ema_count.fill_(2.0)
    book.initialised.fill_(1)
    rows = torch.tensor([[0.1, 0.0], [-0.1, 0.2], [5.0, 4.8], [5.2, 5.0], [4.9, 5.1]])
    _, idx, _ = book(rows.t()[None])  # (1, D=2, L=5)
    assert idx[0].tolist() == [0, 0, 1, 1, 1]
    for k, members in ((0, rows[:2]), (1, rows[2:])):
        s = mu * centres[k] * 2.0 + (1 - mu) * members.sum(0)
        n = mu * 2.0 + (1 - mu) * len(members)
        assert torch.allclose(book.codebook[k], s / n)
        assert torch.isclose(book.ema_count[k], torch.tensor(n))
    # Unused codes stay put while their EMA count is still >= 1 ...
    assert torch.allclose(book.codebook[2:], centres[2:])
    assert torch.allclose(book.ema_count[2:], torch.tensor([mu * 2.0] * 2))
    # ... and restart on rows of the batch once it decays under 1 (2·0.99^k < 1 for k ≥ 69).
    for _ in range(80):
        book(rows.t()[None])
    dist = torch.cdist(book.codebook[2:], rows).min(dim=1).values
    assert float(dist.max()) < 1.0


# -- data and training --------------------------------------------------------------------------


def test_make_windows_counts_and_skips(rng):
    a = rng.standard_normal((100, 9)).astype(np.float32)
    b = rng.standard_normal((30, 9)).astype(np.float32)
    with pytest.warns(UserWarning, match="1 of 2 sequences are shorter than 40"):
        w = make_windows([a, b], length=40, stride=16)
    assert w.shape == ((100 - 40) // 16 + 1, 40, 9) and w.dtype == np.float32
    np.testing.assert_array_equal(w[2], a[32:72])
    with pytest.warns(UserWarning):
        empty = make_windows([b], length=40, stride=16)
    assert empty.shape == (0, 40, 9)


def test_training_beats_the_mean_pose_and_uses_many_codes(rng):
    mix = rng.standard_normal((len(FREQS), 135)) / 2
    train = make_windows([synthetic_take(rng, mix, 480) for _ in range(8)], length=64, stride=16)
    val = make_windows([synthetic_take(rng, mix, 480) for _ in range(2)], length=64, stride=32)
    mean_pose = torch.from_numpy(train.reshape(-1, 135).mean(0))
    baseline = float(rotation_error(mean_pose.expand(*val.shape), torch.from_numpy(val)))
    steps = []
    model, history = train_vqvae(
        train,
        val,
        width=32,
        depth=2,
        codebook_size=64,
        lr=3e-3,
        batch_size=16,
        epochs=16,
        seed=0,
        progress=lambda epoch, step, n: steps.append((epoch, step, n)),
    )
    assert len(history) == 16 and steps[-1] == (16, 13, 13) and len(steps) == 16 * 13
    errors = [h["val_error"] for h in history]
    best = int(np.argmin(errors))
    assert [h["best"] for h in history] == [i == best for i in range(16)]
    scores = evaluate_vqvae(model, val)
    assert scores["rotation_error"] == pytest.approx(errors[best], rel=1e-5)  # best state returned
    assert scores["rotation_error"] < 0.7 * baseline
    assert scores["codes_used"] > 8
    assert not model.training
    for key in ("loss", "recon", "commit", "velocity", "acceleration", "perplexity", "seconds"):
        assert np.isfinite(history[-1][key])


def test_training_is_deterministic_and_seeded(rng):
    windows = rng.standard_normal((12, 32, 135)).astype(np.float32)
    kwargs = {"width": 16, "depth": 1, "codebook_size": 16, "lr": 1e-3, "batch_size": 4}
    a, hist_a = train_vqvae(windows, None, epochs=2, seed=3, **kwargs)
    b, hist_b = train_vqvae(windows, None, epochs=2, seed=3, **kwargs)
    c, _ = train_vqvae(windows, None, epochs=2, seed=4, **kwargs)
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key
    assert not torch.equal(a.quantizer.codebook, c.quantizer.codebook)
    assert [h["loss"] for h in hist_a] == [h["loss"] for h in hist_b]
    # Without validation windows the last epoch is kept, and the history says so.
    assert [h["best"] for h in hist_a] == [False, True]
    assert all(h["val_error"] is None and "no validation" in h["selection"] for h in hist_a)


def test_training_resumes_from_a_model(rng):
    windows = rng.standard_normal((12, 32, 135)).astype(np.float32)
    kwargs = {"width": 16, "depth": 1, "codebook_size": 16, "lr": 1e-3, "batch_size": 4}
    first, _ = train_vqvae(windows, None, epochs=1, seed=3, **kwargs)
    before = {k: v.clone() for k, v in first.state_dict().items()}
    # lr 0: the weights stay exactly those of the starting model, only the codebook's EMA moves.
    resumed, _ = train_vqvae(windows, None, epochs=1, seed=3, init=first, lr=0.0, batch_size=4)
    assert resumed is not first and resumed.config == first.config
    for key, value in first.state_dict().items():
        assert torch.equal(value, before[key]), key  # the starting model is left alone
        if not key.startswith("quantizer."):
            assert torch.equal(resumed.state_dict()[key], value), key
    # The codebook continues from the saved EMA state: replaying the same three batches on a
    # copy of the starting model gives exactly the resumed codebook.
    replay = copy.deepcopy(first).train()
    torch.manual_seed(3)
    order = torch.randperm(12, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        for step in range(3):
            replay(torch.from_numpy(windows)[order[4 * step : 4 * step + 4]])
    for key, value in replay.quantizer.state_dict().items():
        assert torch.equal(resumed.quantizer.state_dict()[key], value), key


def test_training_without_windows_is_a_corpus_error():
    with pytest.raises(CorpusError, match="no VQ-VAE training windows"):
        train_vqvae(np.zeros((0, 64, 135), np.float32), None, epochs=1)


# -- whole takes ---------------------------------------------------------------------------------


def test_encode_sequence_pads_and_chunks_like_one_pass(rng):
    model = initialised_model(rng, width=8, depth=3, codebook_size=32)
    x = rng.standard_normal((1203, 135)).astype(np.float32)
    one = encode_sequence(model, x, chunk=1 << 20)
    assert one.shape == (151,) and one.dtype == np.int64  # ceil(1203 / 8)
    padded = np.concatenate([x, np.repeat(x[-1:], 5, axis=0)])
    with torch.no_grad():
        direct = model.encode(torch.from_numpy(padded)[None])[0].numpy()
    np.testing.assert_array_equal(one, direct)
    assert len(np.unique(one)) > 3  # a meaningful comparison, not all one code
    np.testing.assert_array_equal(encode_sequence(model, x, chunk=64), one)
    single = encode_sequence(model, x[:1])
    with torch.no_grad():
        repeated = model.encode(torch.from_numpy(np.repeat(x[:1], 8, axis=0))[None])[0].numpy()
    np.testing.assert_array_equal(single, repeated)


def test_decode_codes_is_one_pass_and_chunking_matches(rng):
    model = initialised_model(rng, width=8, depth=3, codebook_size=32)
    codes = rng.integers(0, 32, 300)
    out = decode_codes(model, codes)
    assert out.shape == (2400, 135) and out.dtype == np.float32
    with torch.no_grad():
        direct = model.decode(torch.from_numpy(codes)[None])[0].numpy()
    np.testing.assert_allclose(out, direct, atol=1e-6)
    np.testing.assert_allclose(decode_codes(model, codes, chunk=40), out, rtol=1e-4, atol=1e-5)
    # Code by code is not the same: the decoder's receptive field spans many codes.
    piecewise = np.concatenate([decode_codes(model, codes[i : i + 1]) for i in range(10)])
    assert not np.allclose(piecewise, out[:80], atol=1e-3)
    with pytest.raises(ValueError, match="lie in"):
        decode_codes(model, np.array([0, 32]))


def test_code_signatures_are_mean_decoded_poses(rng):
    model = initialised_model(rng, width=8, depth=2, codebook_size=16)
    sig = code_signatures(model, repeat=30, batch_size=5)
    assert sig.shape == (16, 135) and sig.dtype == np.float32
    for c in (0, 7, 15):
        decoded = decode_codes(model, np.full(30, c))
        np.testing.assert_allclose(sig[c], decoded.mean(0), rtol=1e-4, atol=1e-5)
    central = code_signatures(model, repeat=30, central=True)
    np.testing.assert_allclose(
        central[3], decode_codes(model, np.full(30, 3))[60:180].mean(0), rtol=1e-4, atol=1e-5
    )
    assert code_signatures(model, codebook_size=4).shape == (4, 135)


def test_lazy_windows_equal_the_array_and_train_identically(rng):
    from qpg_cli.models.vqvae import make_windows, train_vqvae

    seqs = [rng.normal(size=(n, 135)).astype(np.float32) for n in (300, 250, 50)]
    with pytest.warns(UserWarning, match="shorter than 64"):
        eager = make_windows(seqs, length=64, stride=16)
        lazy = make_windows(seqs, length=64, stride=16, lazy=True)
    assert lazy.shape == eager.shape and len(lazy) == len(eager)
    rows = np.array([0, 5, len(eager) - 1])
    assert np.array_equal(lazy[rows], eager[rows])
    kw = dict(width=16, depth=1, codebook_size=16, batch_size=8, epochs=1, seed=0, lr=1e-3)
    a, _ = train_vqvae(eager, None, **kw)
    b, _ = train_vqvae(lazy, None, **kw)
    for (ka, va), (_, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(va, vb), ka


# -- smooth decoding -----------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["nearest", "linear"])
def test_tied_upsampling_decodes_a_repeated_code_to_a_still_pose(rng, mode):
    model = initialised_model(rng, width=16, depth=2, codebook_size=8)
    codes = torch.full((1, 40), 3)
    with torch.no_grad():
        free = model.decode(codes)[0, 80:240]  # away from the zero-padded ends
        # a free transposed convolution turns a constant into a ripple of the code's period
        assert float(free.std(0).max()) > 1e-3
        tie_upsampling(model, mode=mode)
        assert float(model.decode(codes)[0, 80:240].std(0).max()) < 1e-5
        layer = model.decoder.blocks[0][1]
        ramp = torch.linspace(0.0, 1.0, 32).expand(1, layer.in_channels, 32)
        bend = float(torch.diff(layer(ramp)[..., 4:-4], n=2).abs().max())
    # only linear upsampling keeps a ramp straight
    assert (bend < 1e-5) == (mode == "linear")


def test_the_cpu_presets_decoder_adds_no_jerk_to_smooth_motion(rng):
    """Trained alike with the same seed, the paper's free upsampling decodes smooth motion with
    several times its jerk (a ripple of the code period); the cpu preset's tied upsampling and
    jerk term (docs/method.md §2.1, §2.3) do not, and reconstruct it no worse."""
    cpu = PRESETS["cpu"]
    assert cpu.vq_upsampling != "free" and cpu.vq_alpha_jerk > 0
    mix = rng.standard_normal((len(FREQS), 135)) / 2
    takes = [synthetic_take(rng, mix, 480, noise=0.0) for _ in range(10)]
    train = make_windows(takes[:8], length=64, stride=16)
    kwargs = {"width": 32, "depth": 2, "codebook_size": 64, "lr": 3e-3, "betas": (0.9, 0.99)}
    kwargs.update(batch_size=16, epochs=8, seed=0)
    free, _ = train_vqvae(train, None, **kwargs)
    smooth, _ = train_vqvae(
        train, None, upsampling=cpu.vq_upsampling, alpha_jerk=cpu.vq_alpha_jerk, **kwargs
    )
    # the training left the upsampling weights in the tied subspace
    before = [b[1].weight.detach().clone() for b in smooth.decoder.blocks]
    tie_upsampling(smooth, mode=cpu.vq_upsampling)
    for b, w in zip(smooth.decoder.blocks, before, strict=True):
        torch.testing.assert_close(b[1].weight, w, rtol=0, atol=1e-6)

    def jerk_and_error(model: GestureVQVAE) -> tuple[float, float]:
        jerks, errors = [], []
        for take in takes[8:]:
            decoded = decode_codes(model, encode_sequence(model, take))
            jerks.append(np.abs(np.diff(decoded[40:-40], n=3, axis=0)).mean())
            errors.append(np.abs(decoded - take).mean())
        return float(np.mean(jerks)), float(np.mean(errors))

    truth = float(np.mean([np.abs(np.diff(t[40:-40], n=3, axis=0)).mean() for t in takes[8:]]))
    free_jerk, free_error = jerk_and_error(free)
    smooth_jerk, smooth_error = jerk_and_error(smooth)
    assert free_jerk > 4 * truth  # measured: 6.9x
    assert smooth_jerk < 3 * truth and smooth_jerk < 0.5 * free_jerk  # measured: 2.2x, 0.32x
    assert smooth_error <= free_error


# -- the numpy decoder of qpg match -------------------------------------------------------------


@pytest.mark.parametrize(
    "config",
    [
        {"width": 16, "depth": 1, "codebook_size": 8},
        {"width": 24, "depth": 3, "dilation_growth": 2, "downsample": 2, "codebook_size": 16},
        {"width": 32, "depth": 2, "codebook_size": 32, "code_dim": 8, "downsample": 4},
    ],
)
def test_numpy_decoder_equals_the_torch_decoder(rng, config):
    """The graph of models.vqvae's Decoder (and codebook lookup), read from the stored arrays
    with sizes from the stored configuration: the same motion up to float32 rounding (measured:
    at most 2.1e-7 on outputs of magnitude 0.2 to 0.5)."""
    from qpg_cli.models.vqvae_numpy import NumpyDecoder

    torch.manual_seed(0)
    model = GestureVQVAE(**config).eval()
    with torch.no_grad():
        model.quantizer.codebook.normal_()
    arrays = {k: v.numpy() for k, v in model.state_dict().items()}
    decoder = NumpyDecoder(model.config, arrays)
    assert decoder.frames_per_code == model.frames_per_code
    for length in (1, 7, 180):
        codes = rng.integers(0, config["codebook_size"], length)
        got = decoder.decode(codes)
        expected = decode_codes(model, codes)
        assert got.shape == expected.shape == (length * model.frames_per_code, 135)
        assert got.dtype == np.float32
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)


def test_numpy_decoder_of_a_built_database_equals_the_torch_module(demo_db, rng):
    from qpg_cli.database import open_database
    from qpg_cli.decode import load_vqvae
    from qpg_cli.models.weights import load_module

    with open_database(demo_db) as db:
        decoder = load_vqvae(db)
        model = load_module(db.h5["models/vqvae"], GestureVQVAE)
    codes = rng.integers(0, model.codebook_size, 240)
    np.testing.assert_allclose(decoder.decode(codes), decode_codes(model, codes), rtol=0, atol=1e-5)


def test_numpy_decoder_refuses_arrays_it_cannot_evaluate(rng):
    from qpg_cli.models.vqvae_numpy import NumpyDecoder

    model = GestureVQVAE(width=8, depth=1, codebook_size=4)
    arrays = {k: v.numpy() for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match="unknown to this decoder"):
        NumpyDecoder({**model.config, "kernel": 5}, arrays)
    bad = dict(arrays, **{"decoder.out.weight": np.zeros((135, 8, 5), dtype=np.float32)})
    with pytest.raises(ValueError, match=r"decoder\.out\.weight.*\(135, 8, 5\)"):
        NumpyDecoder(model.config, bad)
    del arrays["decoder.inp.bias"]
    with pytest.raises(ValueError, match=r"lacks the weights 'decoder\.inp\.bias'"):
        NumpyDecoder(model.config, arrays)
    decoder = NumpyDecoder(model.config, {k: v.numpy() for k, v in model.state_dict().items()})
    with pytest.raises(ValueError, match=r"\[0, 4\)"):
        decoder.decode(np.array([0, 4]))
