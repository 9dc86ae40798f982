import numpy as np
import pytest
from scipy import signal
from scipy.signal import windows

from echomark.errors import InputError
from echomark.sensor.pdm import (DECODE_METHODS, PCM_FS_HZ, PDM_FS_HZ, cic_filter, compensation_filter, decode_pdm,
                                 decoder_impulse_response, unpack_bits)
from echomark.sensor.pdm_file import (SERIAL_FOOTER, SERIAL_HEADER, build_serial_frame, encode_pdm, read_pdm_file,
                                      write_pdm_file)
from echomark.simulate.sigma_delta import sigma_delta_modulate


def _inband_snr_db(x, fs, f0, band=(1e3, 100e3)):
    w = windows.blackmanharris(x.size)
    spec = np.abs(np.fft.rfft((x - x.mean()) * w)) ** 2
    f = np.fft.rfftfreq(x.size, 1 / fs)
    tone = np.abs(f - f0) <= 6 * fs / x.size
    inband = (f >= band[0]) & (f <= band[1])
    return 10 * np.log10(spec[tone].sum() / spec[inband & ~tone].sum())


@pytest.mark.parametrize("method", DECODE_METHODS)
def test_sigma_delta_tone_decodes_with_50_db_inband_snr(method):
    # measured: 51.0 dB (multistage, which keeps the modulator's noise up to 100 kHz), 51.9 dB (fir511)
    n = 163840
    t = np.arange(n) / PDM_FS_HZ
    f0 = 40e3 + 11 * PCM_FS_HZ / (n // 10)  # away from bin edges
    x = 0.5 * np.sin(2 * np.pi * f0 * t)
    words = encode_pdm(sigma_delta_modulate(x[None, :]))
    pcm = decode_pdm(words, n_channels=1, method=method)
    assert pcm.shape == (1, n // 10) and pcm.dtype == np.float32 and pcm.flags.c_contiguous
    seg = pcm[0, 600:-600]
    assert _inband_snr_db(seg, PCM_FS_HZ, f0) >= 50.0
    # no delay and unit gain: the decoded tone matches the input at the PCM instants
    ref = 0.5 * np.sin(2 * np.pi * f0 * np.arange(n // 10) / PCM_FS_HZ)[600:-600]
    assert np.sqrt(np.mean((seg - ref) ** 2)) < 0.01


@pytest.mark.parametrize("method", DECODE_METHODS)
def test_bit_k_is_channel_k(method):
    n = 32768
    t = np.arange(n) / PDM_FS_HZ
    x = np.zeros((32, n))
    x[5] = 0.5 * np.sin(2 * np.pi * 30e3 * t)
    x[17] = -0.3  # a DC level
    words = encode_pdm(sigma_delta_modulate(x))
    # channel 5's bit stream is bit 5 of every word
    assert np.array_equal((words >> 5) & 1, sigma_delta_modulate(x[5:6])[0])
    pcm = decode_pdm(words, method=method)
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
    from echomark.sensor.pdm_file import parse_serial_frame

    with pytest.raises(InputError, match="footer"):
        parse_serial_frame(frame)


def test_bad_method_is_an_input_error():
    words = np.zeros(32768, np.uint32)
    for bad in ("fir", "MULTISTAGE", None, 511):
        with pytest.raises(InputError, match="'multistage', 'fir511'"):
            decode_pdm(words, method=bad)
    with pytest.raises(InputError, match="unknown PDM decoding method 'cic'"):
        decoder_impulse_response("cic")


def _reference_decode(words, h, n_channels):
    """Independent float64 reference: centred FIR h on the +/-1 streams (0 beyond the ends), every 10th tick."""
    x = 2.0 * unpack_bits(words, n_channels).astype(np.float64) - 1.0  # (T, C)
    full = signal.oaconvolve(x, np.asarray(h, np.float64)[:, None], mode="full", axes=0)
    half = (len(h) - 1) // 2
    return full[half:half + words.size:10].T


@pytest.mark.parametrize("method", DECODE_METHODS)
@pytest.mark.parametrize("n_words, n_channels", [(32768, 32), (65536, 5)])
def test_decoder_is_its_impulse_response_including_the_ends(method, n_words, n_channels):
    # the multistage kernel (CIC -> 31-tap FIR) must be exactly one centred 175-tap FIR sampled
    # every 10 ticks, ends included: no delay, ceil(T/10) samples, unit gain
    rng = np.random.default_rng(11)
    words = rng.integers(0, 2**32, n_words, dtype=np.uint64).astype(np.uint32)
    h = decoder_impulse_response(method)
    assert h.size % 2 == 1 and np.allclose(h, h[::-1], atol=0) and h.sum() == pytest.approx(1.0, abs=1e-6)
    pcm = decode_pdm(words, n_channels=n_channels, method=method)
    assert pcm.shape == (n_channels, -(-n_words // 10)) and pcm.dtype == np.float32 and pcm.flags.c_contiguous
    ref = _reference_decode(words, h, n_channels)
    err = np.abs(pcm - ref)
    assert err.max() < 2e-6, err.max()
    assert err[:, :20].max() < 2e-6 and err[:, -20:].max() < 2e-6  # the record's ends


def _freqz_db(h, f_hz, fs=PDM_FS_HZ):
    return 20 * np.log10(np.abs(signal.freqz(np.asarray(h, np.float64), worN=np.asarray(f_hz, float), fs=fs)[1]))


def test_multistage_frequency_response():
    h = decoder_impulse_response("multistage")
    assert h.size == 175
    # pass band: flat (designed to +/-0.01 dB over 0-100 kHz)
    assert np.abs(_freqz_db(h, np.linspace(20e3, 90e3, 2001))).max() <= 0.1
    assert np.abs(_freqz_db(h, np.linspace(0, 100e3, 2001))).max() <= 0.02
    # aliasing: at 450 kHz, input frequency f lands on |((f + 225k) mod 450k) - 225k|
    f = np.linspace(0, PDM_FS_HZ / 2, 450001)
    lands = np.abs(((f + 225e3) % 450e3) - 225e3)
    a = _freqz_db(h, f)
    into_band = (f > 225e3) & (lands <= 110e3)
    assert a[into_band].max() <= -90.0  # designed: -96.4 dB
    assert a[f > 225.5e3].max() <= -80.0  # the whole 0-225 kHz output band alias-free (designed: -86.1 dB)
    # a few PDM-rate tones that would land at 50, 50 and 30 kHz
    assert _freqz_db(h, [450e3 - 50e3, 900e3 + 50e3, 1.8e6 - 30e3]).max() <= -90.0
    # the stages: CIC nulls cover 900 kHz*m +/- 110 kHz by >= 100 dB; stage-2 stop band >= 80 dB
    h1 = cic_filter()
    assert h1.size == 25 and h1.sum() == pytest.approx(1.0, abs=1e-6)
    folds = np.concatenate([np.linspace(m * 900e3 - 110e3, m * 900e3 + 110e3, 2001) for m in (1, 2)])
    assert _freqz_db(h1, folds).max() <= -100.0
    g = compensation_filter()
    assert g.size == 31 and g.sum() == pytest.approx(1.0, abs=1e-6) and not g.flags.writeable
    assert _freqz_db(g, np.linspace(225e3, 450e3, 4001), fs=PDM_FS_HZ / 5).max() <= -80.0
    # the reference keeps its documented shape (it rolls off above ~78 kHz)
    ref = decoder_impulse_response("fir511")
    assert _freqz_db(ref, [90e3])[0] == pytest.approx(-1.02, abs=0.05)
    assert _freqz_db(ref, [100e3])[0] == pytest.approx(-6.02, abs=0.05)


def test_multistage_agrees_with_fir511_on_a_modulated_multitone():
    n = 163840
    n_pcm = n // 10
    bin_hz = PCM_FS_HZ / n_pcm
    tones = np.round(np.array([21e3, 33e3, 45e3, 57e3, 69e3, 78e3, 84e3, 90e3]) / bin_hz) * bin_hz
    phases = np.random.default_rng(7).uniform(0, 2 * np.pi, tones.size)
    t = np.arange(n) / PDM_FS_HZ
    x = sum(0.08 * np.sin(2 * np.pi * f * t + p) for f, p in zip(tones, phases))
    words = encode_pdm(sigma_delta_modulate(x[None, :]))
    seg = slice(600, -600)
    ms = decode_pdm(words, n_channels=1)[0, seg].astype(np.float64)
    ref = decode_pdm(words, n_channels=1, method="fir511")[0, seg].astype(np.float64)

    w = windows.blackmanharris(ms.size)
    freqs = np.fft.rfftfreq(ms.size, 1 / PCM_FS_HZ)

    def band_power(y, lo, hi):
        return np.sum(np.abs(np.fft.rfft(y * w)[(freqs >= lo) & (freqs <= hi)]) ** 2)

    def diff_db(lo, hi):
        return 10 * np.log10(band_power(ms - ref, lo, hi) / band_power(ref, lo, hi))

    # where both are flat (fir511 within 0.001 dB up to 76 kHz) they agree: measured -61.3 dB
    assert diff_db(20e3, 75e3) <= -58.0
    # over 20-90 kHz the difference is the reference's roll-off (-0.14 dB at 84, -1.0 dB at 90 kHz):
    # measured -32.9 dB; tone by tone the gain ratio is exactly the analytic one
    assert diff_db(20e3, 90e3) <= -30.0
    n_idx = np.arange(n_pcm)[seg]

    def amplitude(y, f):
        return 2 * np.sum(w * y * np.exp(-2j * np.pi * f * n_idx / PCM_FS_HZ)) / w.sum()

    h_ms, h_ref = decoder_impulse_response("multistage"), decoder_impulse_response("fir511")
    for f in tones:
        a_ms, a_ref = amplitude(ms, f), amplitude(ref, f)
        analytic_db = _freqz_db(h_ms, [f])[0] - _freqz_db(h_ref, [f])[0]
        assert 20 * np.log10(abs(a_ms) / abs(a_ref)) == pytest.approx(analytic_db, abs=0.01)
        assert 20 * np.log10(abs(a_ms) / 0.08) == pytest.approx(0.0, abs=0.1)  # flat to 90 kHz
        # no time shift: equal phases (a 0.001-sample delay would show as >= 2.6e-4 rad at 21 kHz)
        assert abs(np.angle(a_ms / a_ref)) < 1e-4
    xc = signal.correlate(ms, ref, mode="full", method="fft")
    assert signal.correlation_lags(ms.size, ref.size)[np.argmax(xc)] == 0


def test_a_fifo_or_device_is_refused_at_once_not_read_forever(tmp_path):
    import os

    fifo = tmp_path / "x.bin"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="not a regular file"):
        read_pdm_file(fifo)
    (tmp_path / "zero.bin").symlink_to("/dev/zero")
    with pytest.raises(InputError, match="not a regular file"):
        read_pdm_file(tmp_path / "zero.bin")
