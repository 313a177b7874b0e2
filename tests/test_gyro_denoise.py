"""The gyro's white noise taken out where the motion is weaker (agloc.sensors.gyro_denoise), and the image bridge's
variance for the rates' remaining error (agloc.graph.factor_graph._filtered_bridge_variance), alone and with the
deskewing errors of the two scans it bridges, which share those rates (its ``sweep_s``).

Why these tests: a MEMS gyro's noise integrates to as much rotation between two scans as a car body's vibration, so
the filter must keep the motion (a sway, a vibration tone, the bias) while removing the noise between its bands, and
the released sigma must follow the error that is left, not the raw noise's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agloc.errors import AglocError
from agloc.graph.factor_graph import _bridge_variance, _filtered_bridge_variance
from agloc.sensors.gyro_denoise import denoise_gyro

FS = 400.0
N = 2.0e-3  # rad/s/sqrt(Hz), the simulator's MEMS grade


def _record(seconds: float = 60.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """stamps (n,), true rates (n, 3): a 0.3 Hz sway on x, a 12 Hz vibration on y, a bias on z; measured (n, 3)."""
    rng = np.random.default_rng(seed)
    t = 1.7e9 + np.arange(int(seconds * FS)) / FS
    s = t - t[0]
    true = np.zeros((len(t), 3))
    true[:, 0] = 0.05 * np.sin(2 * np.pi * 0.3 * s)
    true[:, 1] = 0.02 * np.sin(2 * np.pi * 12.0 * s + 0.4)
    true[:, 2] = 0.004
    return t, true, true + N * np.sqrt(FS) * rng.standard_normal(true.shape)


def _bridge_errors(err: np.ndarray, span: int = 40) -> np.ndarray:
    """(M, 3) rad: the rate error ``err`` integrated over each 0.1 s interval's midpoint, bridged to zero at both ends
    (what an image pose between two exact scan poses carries)."""
    c = np.concatenate([np.zeros((1, 3)), np.cumsum(err, axis=0) / FS])
    starts = np.arange(0, len(err) - span, span)
    mid = span // 2
    return c[starts + mid] - c[starts] - 0.5 * (c[starts + span] - c[starts])


def test_the_motion_passes_and_the_noise_between_its_bands_goes() -> None:
    t, true, raw = _record()
    d = denoise_gyro(t, raw, N, max_gap_s=0.05)
    inner = slice(int(5 * FS), -int(5 * FS))  # away from the record's ends
    e_raw, e_den = raw[inner] - true[inner], d.gyro[inner] - true[inner]
    assert np.all(e_den.std(axis=0) < 0.35 * e_raw.std(axis=0))
    # the vibration tone keeps its amplitude (its projection on the true tone) and the bias its value
    tone = true[inner, 1] / 0.02
    assert abs(2 * np.mean(d.gyro[inner, 1] * tone) / 0.02 - 1.0) < 0.05
    assert abs(d.gyro[inner, 2].mean() - 0.004) < 3e-4
    # what an image between two scans carries: the bridged angle error at mid-interval
    b_raw, b_den = _bridge_errors(e_raw), _bridge_errors(e_den)
    assert np.all(np.sqrt((b_den**2).mean(axis=0)) < 0.6 * np.sqrt((b_raw**2).mean(axis=0)))


def test_error_spectrum_is_below_the_white_noise_and_matches_the_error_left() -> None:
    t, true, raw = _record(seed=3)
    d = denoise_gyro(t, raw, N, max_gap_s=0.05)
    assert d.error_psd.shape == (len(d.freqs_hz), 3)
    assert np.all(d.error_psd <= 2 * N**2 * (1 + 1e-9)) and np.all(d.error_psd >= 0)
    # the bridged error the spectrum predicts against the one measured (same 0.1 s intervals, mid-interval)
    inner = slice(int(5 * FS), -int(5 * FS))
    measured = np.sqrt((_bridge_errors(d.gyro[inner] - true[inner]) ** 2).mean(axis=0))
    predicted = np.sqrt(_filtered_bridge_variance(d.freqs_hz, d.error_psd, np.array([0.05]), np.array([0.1]))[0])
    np.testing.assert_allclose(predicted, measured, rtol=0.35)


def test_each_run_between_gaps_on_its_own_and_a_short_run_keeps_its_raw_rates() -> None:
    t, _, raw = _record(seconds=30.0)
    t = t.copy()
    t[int(20 * FS):] += 2.0  # an IMU outage of 2 s after 20 s: runs of 20 s and 10 s
    d = denoise_gyro(t, raw, N, max_gap_s=0.05)
    whole = denoise_gyro(t[: int(20 * FS)], raw[: int(20 * FS)], N, max_gap_s=0.05)
    np.testing.assert_allclose(d.gyro[: int(20 * FS)], whole.gyro, atol=1e-12)
    short = np.r_[t[: int(20 * FS)], t[int(20 * FS)] + 10.0 + np.arange(100) / FS]  # a last run of 0.25 s
    rates = np.r_[raw[: int(20 * FS)], raw[:100]]
    d2 = denoise_gyro(short, rates, N, max_gap_s=0.05)
    np.testing.assert_array_equal(d2.gyro[-100:], raw[:100])
    # a record with nothing long enough to filter: its raw rates, and the white noise's bridge variance
    d3 = denoise_gyro(t[:100], raw[:100], N, max_gap_s=0.05)
    np.testing.assert_array_equal(d3.gyro, raw[:100])
    v = _filtered_bridge_variance(d3.freqs_hz, d3.error_psd, np.array([0.05]), np.array([0.1]))[0]
    np.testing.assert_allclose(v, _bridge_variance(N, np.array([0.05]), np.array([0.1]))[0], rtol=0.07)


@pytest.mark.parametrize(("gyro", "density", "match"), [
    (np.full((10, 3), np.nan), N, "NaN"),
    (np.zeros((10, 2)), N, "shape"),
    (np.zeros((10, 3)), 0.0, "noise_density"),
])
def test_bad_input_is_named(gyro: np.ndarray, density: float, match: str) -> None:
    with pytest.raises(AglocError, match=match):
        denoise_gyro(np.arange(10) / FS, gyro, density, max_gap_s=0.05)


def test_filtered_bridge_variance_of_white_noise_is_the_brownian_bridge() -> None:
    f = np.fft.rfftfreq(1024, 1 / FS)
    tau = np.linspace(0.0, 0.1, 11)
    span = np.full(11, 0.1)
    got = _filtered_bridge_variance(f, np.full((len(f), 3), 2 * N**2), tau, span)
    want = _bridge_variance(N, tau, span)
    np.testing.assert_allclose(got[:, 0], want, rtol=0.07, atol=1e-12)  # less the part above Nyquist
    assert got[0, 0] == pytest.approx(0.0, abs=1e-15) and got[-1, 2] == pytest.approx(0.0, abs=1e-15)


def test_a_real_imu_record_keeps_its_turns(realdata: Path) -> None:
    """The real ROS1 bag's 30 Hz IMU (robot_localization's test drive, 395 s, 315 deg of turns): the filter runs on a
    real record's timing, and the heading integrated from the denoised rates stays on the raw one's (the turns
    are the strongest part of the spectrum and pass), while the noise between them goes."""
    from agloc.config import ImuSensor
    from agloc.io.rosbag import read_imu

    imu = read_imu(realdata / "bags" / "robot_localization_test1.bag",
                   ImuSensor(topic="/imu/data", rate_hz=30.0, max_gap_s=0.05))
    d = denoise_gyro(imu.stamps, imu.gyro, N, max_gap_s=0.05)
    dt = np.diff(imu.stamps)
    raw, den = np.cumsum(imu.gyro[:-1, 2] * dt), np.cumsum(d.gyro[:-1, 2] * dt)
    assert np.degrees(np.sum(np.abs(imu.gyro[:-1, 2]) * dt)) > 200.0
    assert np.degrees(np.abs(raw - den).max()) < 0.3
    assert np.all(np.isfinite(d.gyro)) and np.all((imu.gyro - d.gyro).std(axis=0) > 0.5 * N * np.sqrt(30.0))


def _deskew_bridge_errors(err: np.ndarray, fs: float, sweep: int, at: int) -> np.ndarray:
    """(M, 3) rad: an image ``at`` samples after scan a, between scans a and b one sweep (``sweep`` samples) apart, each
    deskewed with rates of error ``err``: the two scans' deskewing errors ``D = -sum K(u) err(u) / fs`` (K(u) =
    sign(u) (1/2 - |u| / sweep) about mid-sweep) interpolated at the image, plus the bridge between them."""
    c = np.concatenate([np.zeros((1, 3)), np.cumsum(err, axis=0) / fs])
    u = (np.arange(sweep) + 0.5 - sweep / 2) / sweep  # sample midpoints about mid-sweep, in sweeps
    K = np.sign(u) * (0.5 - np.abs(u))
    g = at / sweep
    out = []
    for a in range(sweep, len(err) - 2 * sweep, sweep):
        b = a + sweep
        Da = -(K[:, None] * err[a - sweep // 2:a + sweep // 2]).sum(0) / fs
        Db = -(K[:, None] * err[b - sweep // 2:b + sweep // 2]).sum(0) / fs
        out.append((1 - g) * Da + g * Db + (c[a + at] - c[a]) - g * (c[b] - c[a]))
    return np.array(out)


def test_deskew_and_bridge_variance_of_white_noise_is_its_weights_energy() -> None:
    """For white rate noise the variance is N^2 times the integral of the image's squared weight in time: the two
    scans' deskewing kernels (interpolated) and the bridge's, on one grid, against the spectral formula."""
    fs, sweep, span = 20000.0, 0.1, 0.1
    for tau in (0.0, 0.033, 0.05, 0.09):
        s = np.arange(-sweep / 2, span + sweep / 2, 1 / fs) + 0.5 / fs
        g = tau / span

        def K(x: np.ndarray) -> np.ndarray:
            return np.where(np.abs(x) < sweep / 2, np.sign(x) * (0.5 - np.abs(x) / sweep), 0.0)

        h = -(1 - g) * K(s) - g * K(s - span) + ((s > 0) & (s < tau)) - g * ((s > 0) & (s < span))
        want = N**2 * np.sum(h**2) / fs
        f = np.linspace(0.0, 5000.0, 200001)
        got = _filtered_bridge_variance(f, np.full((len(f), 3), 2 * N**2), np.array([tau]), np.array([span]),
                                        sweep)[0]
        np.testing.assert_allclose(got, want, rtol=0.02)
    # with the scans' deskewing errors the image errs less than bridge and scans apart would (they share the noise)
    alone = _bridge_variance(N, np.array([0.033]), np.array([0.1]))[0]
    f = np.linspace(0.0, 5000.0, 200001)
    both = _filtered_bridge_variance(f, np.full((len(f), 3), 2 * N**2), np.array([0.033]), np.array([0.1]),
                                     0.1)[0, 0]
    deskew_each = N**2 * sweep / 12  # the kernel's energy: 2 int_0^{T/2} (1/2 - u/T)^2 du = T / 12
    assert both < alone + ((1 - 0.33) ** 2 + 0.33**2) * deskew_each


def test_deskew_and_bridge_variance_matches_the_error_left_by_the_denoising() -> None:
    """On a denoised record (a sway, a vibration tone and a bias under MEMS noise) the image's error between two scans
    deskewed with the same rates: measured against the one the rates' error spectrum predicts."""
    t, true, raw = _record(seed=5)
    d = denoise_gyro(t, raw, N, max_gap_s=0.05)
    inner = slice(int(5 * FS), -int(5 * FS))
    err = d.gyro[inner] - true[inner]
    for at in (8, 13, 20):  # 0.02, 0.0325, 0.05 s after scan a
        measured = np.sqrt((_deskew_bridge_errors(err, FS, 40, at) ** 2).mean(axis=0))
        predicted = np.sqrt(_filtered_bridge_variance(d.freqs_hz, d.error_psd, np.array([at / FS]),
                                                      np.array([0.1]), 0.1)[0])
        np.testing.assert_allclose(predicted, measured, rtol=0.35)
