import numpy as np
import pytest
from scipy.signal import windows

from echomark.errors import InputError
from echomark.sensor.pdm import (PCM_FS_HZ, PDM_FS_HZ, SERIAL_FOOTER, SERIAL_HEADER, build_serial_frame, decode_pdm,
                                 encode_pdm, read_pdm_file, sigma_delta_modulate, write_pdm_file)


def _inband_snr_db(x, fs, f0, band=(1e3, 100e3)):
    w = windows.blackmanharris(x.size)
    spec = np.abs(np.fft.rfft((x - x.mean()) * w)) ** 2
    f = np.fft.rfftfreq(x.size, 1 / fs)
    tone = np.abs(f - f0) <= 6 * fs / x.size
    inband = (f >= band[0]) & (f <= band[1])
    return 10 * np.log10(spec[tone].sum() / spec[inband & ~tone].sum())


def test_sigma_delta_tone_decodes_with_50_db_inband_snr():
    n = 163840
    t = np.arange(n) / PDM_FS_HZ
    f0 = 40e3 + 11 * PCM_FS_HZ / (n // 10)  # away from bin edges
    x = 0.5 * np.sin(2 * np.pi * f0 * t)
    words = encode_pdm(sigma_delta_modulate(x[None, :]))
    pcm = decode_pdm(words, n_channels=1)
    assert pcm.shape == (1, n // 10)
    seg = pcm[0, 600:-600]
    assert _inband_snr_db(seg, PCM_FS_HZ, f0) >= 50.0
    # no delay and unit gain: the decoded tone matches the input at the PCM instants
    ref = 0.5 * np.sin(2 * np.pi * f0 * np.arange(n // 10) / PCM_FS_HZ)[600:-600]
    assert np.sqrt(np.mean((seg - ref) ** 2)) < 0.01


def test_bit_k_is_channel_k():
    n = 32768
    t = np.arange(n) / PDM_FS_HZ
    x = np.zeros((32, n))
    x[5] = 0.5 * np.sin(2 * np.pi * 30e3 * t)
    x[17] = -0.3  # a DC level
    words = encode_pdm(sigma_delta_modulate(x))
    # channel 5's bit stream is bit 5 of every word
    assert np.array_equal((words >> 5) & 1, sigma_delta_modulate(x[5:6])[0])
    pcm = decode_pdm(words)
    rms = np.sqrt(np.mean(pcm[:, 300:-300] ** 2, axis=1))
    assert rms[5] == pytest.approx(0.5 / np.sqrt(2), rel=0.02)
    assert np.mean(pcm[17, 300:-300]) == pytest.approx(-0.3, abs=0.01)
    others = np.delete(np.arange(32), [5, 17])
    assert rms[others].max() < 0.01


def test_word_counts_and_dtypes_are_checked(tmp_path):
    with pytest.raises(InputError, match="multiple of 32768"):
        decode_pdm(np.zeros(1000, np.uint32))
    with pytest.raises(InputError, match="empty"):
        decode_pdm(np.zeros(0, np.uint32))
    with pytest.raises(InputError, match="32-bit"):
        decode_pdm(np.zeros(32768, np.float32))
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(InputError, match="empty.bin: file is empty"):
        read_pdm_file(tmp_path / "empty.bin")
    (tmp_path / "odd.bin").write_bytes(b"\0" * 4001)
    with pytest.raises(InputError, match="whole number"):
        read_pdm_file(tmp_path / "odd.bin")
    (tmp_path / "short.bin").write_bytes(b"\0" * 4 * 40000)
    with pytest.raises(InputError, match="short.bin: 40000 PDM words is not a multiple"):
        read_pdm_file(tmp_path / "short.bin")


def test_bare_and_framed_files_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    words = rng.integers(0, 2**32, 32768, dtype=np.uint64).astype(np.uint32)
    write_pdm_file(tmp_path / "a.bin", words)
    back, index = read_pdm_file(tmp_path / "a.bin")
    assert index is None and np.array_equal(back, words)
    write_pdm_file(tmp_path / "b.bin", words, index=42)
    raw = np.fromfile(tmp_path / "b.bin", dtype="<u4")
    assert raw[0] == SERIAL_HEADER and raw[-1] == SERIAL_FOOTER and raw[1] == 42
    back, index = read_pdm_file(tmp_path / "b.bin")
    assert index == 42 and np.array_equal(back, words)
    frame = build_serial_frame(words, 7)
    frame[-1] = 0
    from echomark.sensor.pdm import parse_serial_frame

    with pytest.raises(InputError, match="footer"):
        parse_serial_frame(frame)
