"""A gyro's white noise taken out where the motion it measures is weaker than the noise.

A MEMS gyro (2e-3 rad/s/sqrt(Hz)) integrates to 0.015 deg of rotation error between two LiDAR scans 0.1 s
apart, as large as the 8-20 Hz vibration of a car body that the camera's rotation carries and that 10 Hz scans
cannot resolve. The motion is not white: its power sits in a few bands (turns and sway below a few Hz, the
engine and road in a band above), while the sensor's noise is flat at the datasheet's density. A Wiener gain
per frequency and time, ``max(0, 1 - noise / power)`` with the power measured from the record itself (a short-
time spectrum smoothed over a few seconds), keeps the bands where the motion stands above the noise and removes
the noise between them. Zero phase, so nothing is delayed; where the motion is strong (turns, the vibration
band) the rates pass unchanged.

Measured on the calibration drives of ``benchmarks/bench_accuracy.py`` (docs/accuracy.md): with the true scan
poses as anchors, the rotation between two scans from the raw MEMS rates errs 0.0229 deg mean at the images of
a vibrating drive (a cubic through the scans 0.0434), from the denoised rates 0.0140.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agloc.errors import AglocError
from agloc.sensors.data import ImuData

WINDOW_S = 2.56
"""Short-time spectrum window, s (1024 samples at 400 Hz): 0.39 Hz resolution, fine enough to separate the
body's sway (0.1-1 Hz) from the vibration band and short enough to follow a car that stops and starts."""

SMOOTH_S = 5.0
"""The power of each frequency is averaged over this much time either side of a frame (and over the two
neighbouring frequencies): an estimate from one frame alone scatters by 100 %, and the gain with it."""


@dataclass(frozen=True)
class DenoisedGyro:
    """The denoised rates and what they still err by.

    gyro: (N, 3) rad/s, IMU frame. freqs_hz: (F,). error_psd: (F, 3) (rad/s)^2/Hz, one-sided, per axis: the
    spectrum of the rates' remaining error averaged over the record: the noise the gain passes and the motion it
    removes, as the record's own spectrum has them (2 density^2 one-sided is the raw noise's), and the white noise
    itself where a run was too short to filter. Why: an image
    pose through the IMU between two scans carries this error integrated over the bridge
    (``agloc.graph.factor_graph.image_rotation_covariance``), no longer the raw gyro's white noise.
    """

    gyro: np.ndarray
    freqs_hz: np.ndarray
    error_psd: np.ndarray


KEEP_BINS = 2
"""The lowest bins pass unchanged (0 and 0.39 Hz with the 2.56 s window): Hann's main lobe spreads a constant, the
bias, over them, and a gain below 1 there would scale the bias down (by 20 % for a 4e-3 rad/s bias under a MEMS
gyro's noise); the bridges between scans remove what noise is left that slow."""


def denoise_gyro(stamps: np.ndarray, gyro: np.ndarray, noise_density: float, *, max_gap_s: float,
                 window_s: float = WINDOW_S, smooth_s: float = SMOOTH_S) -> DenoisedGyro:
    """``gyro`` (N, 3) rad/s, IMU frame, at ``stamps`` (N,) s, with the white noise of ``noise_density``
    rad/s/sqrt(Hz) removed where the motion's own power is below it (a zero-phase Wiener gain per frequency and
    time, see the module's docstring).

    Each run of samples without a gap over ``max_gap_s`` is filtered on its own, as if evenly sampled at its mean
    rate; a run shorter than the window keeps its raw rates. The bias passes unchanged (:data:`KEEP_BINS`)."""
    t = np.asarray(stamps, dtype=np.float64).reshape(-1)
    w = np.asarray(gyro, dtype=np.float64)
    if w.shape != (len(t), 3):
        raise AglocError(f"denoise_gyro: gyro needs shape ({len(t)}, 3) for {len(t)} stamps, got {w.shape}")
    if not (np.isfinite(noise_density) and noise_density > 0):
        raise AglocError(f"denoise_gyro: noise_density must be positive and finite, got {noise_density!r}")
    if not np.all(np.isfinite(w)):
        raise AglocError("denoise_gyro: the gyro rates hold NaN or infinite values")
    white = 2.0 * noise_density**2  # one-sided PSD of the sensor's white noise
    out = w.copy()
    cuts = np.flatnonzero(np.diff(t) > max_gap_s) + 1 if len(t) >= 2 else np.zeros(0, dtype=np.int64)
    parts: list[tuple[np.ndarray, np.ndarray, int]] = []  # (freqs, relative error (F, 3), samples) of each filtered run
    raw_samples = 0
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(t)], strict=True):
        fs = (b - a - 1) / float(t[b - 1] - t[a]) if b - a >= 2 and t[b - 1] > t[a] else 0.0
        nper = int(round(window_s * fs))
        if nper < 16 or b - a < nper:
            raw_samples += b - a
            continue
        hop = nper // 4
        win = np.hanning(nper + 1)[:-1]  # periodic Hann
        # E|Z|^2 of white noise with per-sample variance density^2 * fs under stft's scaling (FFT(x w) / sum w)
        noise = noise_density**2 * fs * float(np.sum(win**2)) / float(np.sum(win)) ** 2
        m = max(1, int(round(smooth_s * fs / hop)))
        err_axes = []
        for k in range(3):  # one axis at a time: an hour at 400 Hz is 5,600 frames of 513 bins each
            Z = _stft(w[a:b, k], win, hop)  # (F, T)
            P = _box(_box(np.abs(Z) ** 2, 1, axis=0), m, axis=1)
            G = np.clip(1.0 - noise / np.maximum(P, 1e-300), 0.0, 1.0)
            G[:KEEP_BINS] = 1.0
            out[a:b, k] = _istft(Z * G, win, hop, b - a)
            # the error left, relative to the white noise: the noise passed (G^2) and the motion removed
            # ((1 - G)^2 of its power, P - noise: unclipped, so that the noise's own scatter above and below its
            # mean cancels in the average instead of counting as motion lost), averaged over the frames
            err_axes.append(np.clip((G**2 + (1.0 - G) ** 2 * (P / noise - 1.0)).mean(axis=1), 0.0, 1.0))
        err = np.stack(err_axes)  # (3, F)
        parts.append((np.fft.rfftfreq(nper, 1.0 / fs), err.T, b - a))
    if not parts:  # nothing long enough to filter: the raw rates, white up to the sampling's Nyquist frequency
        nyquist = 0.5 / max(float(np.median(np.diff(t))), 1e-6) if len(t) >= 2 else 1.0
        f0 = np.linspace(0.0, nyquist, 513)
        return DenoisedGyro(out, f0, np.full((len(f0), 3), white))
    f0 = max(parts, key=lambda p: len(p[0]))[0]
    total = sum(n for *_, n in parts) + raw_samples
    rel = raw_samples / total * np.ones((len(f0), 3))  # the error relative to the white noise
    for f, g, n in parts:
        rel += n / total * np.column_stack([np.interp(f0, f, g[:, k], right=1.0) for k in range(3)])
    return DenoisedGyro(out, f0, white * rel)


def denoised_imu(imu: ImuData, noise_density: float, *, max_gap_s: float) -> tuple[ImuData, DenoisedGyro]:
    """``imu`` with its gyro rates through :func:`denoise_gyro` (accelerations unchanged), and the filter's
    result (its error spectrum)."""
    d = denoise_gyro(imu.stamps, imu.gyro, noise_density, max_gap_s=max_gap_s)
    return ImuData(imu.stamps, imu.acc, d.gyro, imu.orientation), d


def _stft(x: np.ndarray, win: np.ndarray, hop: int) -> np.ndarray:
    """(F, T) complex: the short-time spectrum of ``x`` (n,) with window ``win`` (nper,) every ``hop`` samples,
    scaled FFT(x win) / sum(win), half a window of zeros before and after (and up to a whole hop at the end), as
    ``scipy.signal.stft`` computes it by default (agreeing to 1e-15; numpy's FFT here spares each odometry chunk's
    process scipy.signal's import, 1.3 s)."""
    nper = len(win)
    xp = np.concatenate([np.zeros(nper // 2), x, np.zeros(nper // 2)])
    frames = -(-(len(xp) - nper) // hop) + 1
    xp = np.concatenate([xp, np.zeros((frames - 1) * hop + nper - len(xp))])
    idx = np.arange(nper)[None, :] + hop * np.arange(frames)[:, None]
    return np.fft.rfft(xp[idx] * win, axis=1).T / np.sum(win)


def _istft(Z: np.ndarray, win: np.ndarray, hop: int, n: int) -> np.ndarray:
    """(n,) the signal of the short-time spectrum ``Z`` (F, T) of :func:`_stft`: each frame's inverse FFT windowed
    again, overlapped and added, divided by the windows' summed squares (``scipy.signal.istft``)."""
    nper = len(win)
    frames = np.fft.irfft(Z.T * np.sum(win), n=nper, axis=1) * win  # (T, nper)
    total = (len(frames) - 1) * hop + nper
    y, norm = np.zeros(total), np.zeros(total)
    for i, frame in enumerate(frames):
        y[i * hop:i * hop + nper] += frame
        norm[i * hop:i * hop + nper] += win**2
    y = np.divide(y, norm, out=y, where=norm > 1e-10)
    return y[nper // 2: nper // 2 + n]


def _box(x: np.ndarray, half: int, axis: int) -> np.ndarray:
    """Mean over ``2 half + 1`` neighbours along ``axis``, fewer at the ends (each end's own count)."""
    c = np.cumsum(np.moveaxis(x, axis, -1), axis=-1)
    c = np.concatenate([np.zeros(c.shape[:-1] + (1,)), c], axis=-1)
    n = x.shape[axis]
    lo = np.clip(np.arange(n) - half, 0, n)
    hi = np.clip(np.arange(n) + half + 1, 0, n)
    return np.moveaxis((c[..., hi] - c[..., lo]) / (hi - lo), -1, axis)
