"""Audio decoding by content, downmix, resampling and the errors a user can cause."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf

from qpg_cli.audio import SAMPLE_RATE, audio_info, load_audio, resample_audio
from qpg_cli.errors import AudioError


def test_pcm16_wav(samples):
    path = samples / "beat" / "2_scott_0_3_3.wav"
    info = audio_info(path)
    assert (info.format, info.subtype, info.sample_rate, info.channels) == (
        "WAV",
        "PCM_16",
        16000,
        1,
    )
    assert info.frames == 1_088_000
    assert info.duration == pytest.approx(68.0)
    y = load_audio(path)
    assert y.dtype == np.float32 and y.shape == (1_088_000,)
    assert np.abs(y).max() <= 1.0 and np.abs(y).max() > 0.1
    # PCM16 decodes to exact multiples of 2**-15.
    assert np.array_equal(y * 32768, np.round(y * 32768))


def test_pcm24_equals_pcm16_after_scaling(samples):
    pcm16 = load_audio(samples / "beat" / "2_scott_0_3_3.wav")
    pcm24 = load_audio(samples / "beat" / "2_scott_0_3_3.pcm24.wav")
    assert audio_info(samples / "beat" / "2_scott_0_3_3.pcm24.wav").subtype == "PCM_24"
    assert np.array_equal(pcm16, pcm24)


def test_float32_wav(samples):
    path = samples / "beat" / "2_scott_0_1_1.wav"
    info = audio_info(path)
    assert info.subtype == "FLOAT"
    assert info.duration == pytest.approx(64.097, abs=1e-3)
    y = load_audio(path)
    assert y.shape == (1_025_558,)
    assert np.all(np.isfinite(y))


def test_mp3_named_wav_is_decoded_by_content(samples):
    path = samples / "beat" / "2_scott_0_103_103_28s.mp3-named-wav.wav"
    info = audio_info(path)
    assert info.format == "MP3"
    assert (info.sample_rate, info.channels) == (44100, 2)
    y = load_audio(path)
    assert y.ndim == 1
    assert len(y) == pytest.approx(info.duration * SAMPLE_RATE, abs=2)
    assert np.abs(y).max() > 0.1  # real speech, not silence


def test_24k_tts_resampled_to_16k(samples):
    path = samples / "other" / "dsgplus_tts_24k.wav"
    assert audio_info(path).sample_rate == 24000
    y = load_audio(path)
    assert len(y) == round(9.264 * 16000)
    native = load_audio(path, sr=24000)
    assert len(native) == 222_336
    # Resampling keeps the speech's level (speech energy lies well below the 8 kHz cut-off).
    rms = np.sqrt(np.mean(y.astype(np.float64) ** 2))
    rms_native = np.sqrt(np.mean(native.astype(np.float64) ** 2))
    assert rms == pytest.approx(rms_native, rel=0.02)


def test_resampling_keeps_pitch(tmp_path):
    sr = 24000
    t = np.arange(sr) / sr
    sf.write(tmp_path / "tone.wav", 0.5 * np.sin(2 * np.pi * 440.0 * t), sr, subtype="PCM_16")
    y = load_audio(tmp_path / "tone.wav")
    assert len(y) == 16000
    spectrum = np.abs(np.fft.rfft(y * np.hanning(len(y))))
    assert np.argmax(spectrum) * SAMPLE_RATE / len(y) == pytest.approx(440.0, abs=1.0)


def test_stereo_is_averaged_and_float_clipped(tmp_path, rng):
    left = rng.uniform(-0.5, 0.5, 800).astype(np.float32)
    right = rng.uniform(-0.5, 0.5, 800).astype(np.float32)
    right[10] = 3.0  # a float file may exceed full scale
    left[10] = 3.0
    sf.write(tmp_path / "st.wav", np.stack([left, right], axis=1), 16000, subtype="FLOAT")
    y = load_audio(tmp_path / "st.wav")
    expected = np.clip((left + right) / 2, -1, 1)
    np.testing.assert_allclose(y, expected, atol=1e-7)
    assert y[10] == 1.0


def test_loading_is_deterministic(samples):
    path = samples / "other" / "dsgplus_tts_24k.wav"
    assert load_audio(path).tobytes() == load_audio(path).tobytes()


def test_resample_identity_and_bad_rates():
    y = np.linspace(-1, 1, 10, dtype=np.float32)
    assert resample_audio(y, orig_sr=16000, sr=16000) is y
    with pytest.raises(ValueError):
        resample_audio(y, orig_sr=0, sr=16000)


def _one_line(exc: pytest.ExceptionInfo, path) -> str:
    text = str(exc.value)
    assert "\n" not in text
    assert str(path) in text
    return text


def test_empty_wav_is_an_error(tmp_path):
    path = tmp_path / "empty.wav"
    sf.write(path, np.zeros((0, 1), dtype=np.float32), 16000, subtype="PCM_16")
    with pytest.raises(AudioError) as exc:
        load_audio(path)
    assert "no audio samples" in _one_line(exc, path)


def test_text_named_wav_is_an_error(tmp_path):
    path = tmp_path / "notes.wav"
    path.write_text("this is not audio\n")
    for fn in (load_audio, audio_info):
        with pytest.raises(AudioError) as exc:
            fn(path)
        assert "cannot be decoded as audio" in _one_line(exc, path)


def test_missing_file_is_an_error(tmp_path):
    path = tmp_path / "nowhere.wav"
    with pytest.raises(AudioError) as exc:
        load_audio(path)
    assert "does not exist" in _one_line(exc, path)
    with pytest.raises(AudioError):
        audio_info(tmp_path)  # a folder


def test_non_finite_samples_are_an_error(tmp_path):
    y = np.zeros(1600, dtype=np.float32)
    y[800] = np.nan
    path = tmp_path / "nan.wav"
    sf.write(path, y, 16000, subtype="FLOAT")
    with pytest.raises(AudioError) as exc:
        load_audio(path)
    assert "non-finite" in _one_line(exc, path) and "0.050 s" in str(exc.value)


def _flac_declaring(path, frames: int) -> None:
    """A tenth of a second of silence as FLAC (under 100 bytes) whose header declares ``frames``."""
    sf.write(path, np.zeros(1600, dtype=np.float32), 16000, format="FLAC")
    data = bytearray(path.read_bytes())
    # STREAMINFO follows "fLaC" and its 4-byte block header; the total sample count is the low
    # 36 bits of its bytes 10-17
    fields = int.from_bytes(data[18:26], "big")
    data[18:26] = ((fields >> 36 << 36) | frames).to_bytes(8, "big")
    path.write_bytes(bytes(data))


def test_a_header_declaring_more_samples_than_the_file_holds_is_refused(tmp_path):
    flac = tmp_path / "damaged.flac"
    _flac_declaring(flac, 10 * 60 * 16000)  # ten minutes in 99 bytes: it allocated them all
    size = flac.stat().st_size
    assert sf.info(flac).frames == 9_600_000
    for read in (audio_info, load_audio):
        with pytest.raises(AudioError) as exc:
            read(flac)
        assert str(exc.value) == (
            f"{flac}: declares 9600000 samples per channel, more than its {size} bytes can hold "
            "(a damaged header) (re-export the recording)"
        )


def test_a_header_declaring_more_than_max_audio_seconds_is_refused(tmp_path):
    flac = tmp_path / "days.flac"
    _flac_declaring(flac, 2**36 - 1)  # the most a FLAC header can declare: 49.7 days at 16 kHz
    with pytest.raises(AudioError, match=r"declares 1193\.0 h of audio .* more than the 3 h"):
        audio_info(flac)


@pytest.mark.parametrize("special", ["folder", "device"])
def test_a_folder_or_device_is_refused_unopened(special, tmp_path):
    path = tmp_path if special == "folder" else "/dev/zero"
    kind = "a folder" if special == "folder" else "a character device"
    hint = "" if special == "folder" else " (give a regular file)"
    for read in (audio_info, load_audio):
        with pytest.raises(AudioError) as exc:
            read(path)
        assert str(exc.value) == f"{path}: is {kind}, expected an audio file{hint}"
