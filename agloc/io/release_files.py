"""Text and point files of a released sequence: writers and strict readers.

Every file here is read by people and programs that did not write it, so the readers are strict:
a line that breaks the format raises a ``ReleaseError`` naming the file and the line number, never
a numpy or Python exception. Writers produce the same bytes for the same arrays (fixed decimal
formats, ``\\n`` line ends, no timestamps), so a release's manifest is reproducible.

Files (one line per released image, in the order of ``images/``):

- ``poses.txt``: 16 numbers, the row-major 4x4 ``T_map_lidar`` (ground LiDAR pose in the city ENU
  mapping frame, metres).
- ``poses_cam.tum``: ``timestamp tx ty tz qx qy qz qw``, the camera pose ``T_map_cam`` (TUM RGB-D
  format, read by evo, COLMAP scripts and most SLAM tools).
- ``poses_cam_kitti.txt``: 12 numbers, the first three rows of ``T_map_cam`` (KITTI odometry format;
  its stamps are ``times.txt``).
- ``poses_sigma.txt``: ``sigma_position_m sigma_rotation_deg`` from the graph marginals: half the radius
  holding 95.45 % of the 3-D error (``agloc.graph.factor_graph.radial_sigma``), so 2 sigma holds what it holds in 1-D.
- ``times.txt``: the image stamp, seconds on the sensor clock, 9 decimals.
- ``patch_index.txt``: ``image patch cx cy cz`` (file names, then the patch centre in ENU metres).
- ``gnss_prior.txt``: ``x y z`` the noisy GNSS position of the image, ENU metres.
- ``calib/intrinsics.txt`` and ``calib/T_cam_lidar.txt``: ``key value...`` lines and a 4x4 matrix,
  with the convention in ``#`` header lines.

And the release's ``release.json`` and a publish target's ``latest.json`` (:func:`load_release_json`,
:func:`pointer_version`), which every reader checks the same way.
"""

from __future__ import annotations

import datetime
import json
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from agloc.errors import ReleaseError
from agloc.io.atomic import write_bytes_atomic, write_text_atomic  # noqa: F401 - re-exported for the release writers

if TYPE_CHECKING:
    from agloc.types import JsonObject

MAX_TEXT_BYTES = 256 * 1024 * 1024
"""Largest text file a reader accepts; a release's text files are a few MB."""

_NUMBER = re.compile(r"^[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?$")
SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
"""A file name a release may reference: no separators, no leading dot, no ``..`` tricks."""

_LAS_DATE = datetime.date(2000, 1, 1)  # fixed so patch bytes do not depend on the day they were cut


# ----------------------------------------------------------------------------------------------
# Writing helpers


def _fmt(values: Iterable[float], fmt: str) -> str:
    # "-0.000000000" and "0.000000000" differ in bytes only; normalise so equal arrays give equal files
    out = []
    for v in values:
        s = fmt % v
        if s.startswith("-") and float(s) == 0.0:
            s = s[1:]
        out.append(s)
    return " ".join(out)


# ----------------------------------------------------------------------------------------------
# Parsing helpers


def _decode(data: bytes, where: str) -> list[str]:
    if len(data) > MAX_TEXT_BYTES:
        raise ReleaseError(f"{where}: {len(data)} bytes is larger than the {MAX_TEXT_BYTES} a release text "
                           "file may have")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ReleaseError(f"{where}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    if "\x00" in text:
        raise ReleaseError(f"{where}: holds a NUL byte; release text files are plain text")
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    return lines


def _read(path: str | Path) -> bytes:
    from agloc.io.regular import require_regular_file

    p = Path(path)
    require_regular_file(p, "release or submission file", ReleaseError)
    try:
        size = p.stat().st_size
        if size > MAX_TEXT_BYTES:
            raise ReleaseError(f"{p}: {size} bytes is larger than the {MAX_TEXT_BYTES} a release text file may have")
        return p.read_bytes()
    except FileNotFoundError:
        raise ReleaseError(f"{p}: file missing from the release") from None
    except OSError as exc:
        raise ReleaseError(f"{p}: cannot read: {exc.strerror or exc}") from None


def _numbers(tokens: Sequence[str], where: str, lineno: int) -> list[float]:
    out = []
    for tok in tokens:
        if not _NUMBER.match(tok):
            raise ReleaseError(f"{where}:{lineno}: {tok[:40]!r} is not a decimal number")
        v = float(tok)
        if not np.isfinite(v):
            raise ReleaseError(f"{where}:{lineno}: {tok[:40]!r} is not finite")
        out.append(v)
    return out


def _data_lines(lines: list[str], where: str) -> list[tuple[int, list[str]]]:
    """(line number, tokens) of the non-comment lines; ``\\r`` and tabs are refused to keep one format."""
    out = []
    for i, line in enumerate(lines, start=1):
        if "\r" in line or "\t" in line:
            raise ReleaseError(f"{where}:{i}: carriage return or tab; fields are separated by single spaces")
        if line.startswith("#"):
            continue
        if not line.strip():
            raise ReleaseError(f"{where}:{i}: empty line")
        out.append((i, line.split(" ")))
    return out


def _table(data: bytes, where: str, ncols: int, what: str) -> np.ndarray:
    rows = []
    for lineno, toks in _data_lines(_decode(data, where), where):
        if len(toks) != ncols:
            raise ReleaseError(f"{where}:{lineno}: needs {ncols} values ({what}), got {len(toks)}")
        rows.append(_numbers(toks, where, lineno))
    return np.asarray(rows, dtype=np.float64).reshape(len(rows), ncols)


# ----------------------------------------------------------------------------------------------
# poses.txt


def format_poses(poses: np.ndarray) -> str:
    """poses: (K, 4, 4) float64 ``T_map_lidar`` -> text, 16 row-major values a line."""
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ReleaseError(f"poses must be a (K, 4, 4) array, got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ReleaseError("poses hold NaN or Inf; a released pose must be finite")
    return "".join(_fmt(T.reshape(16), "%.9f") + "\n" for T in P)


def write_poses(path: str | Path, poses: np.ndarray) -> None:
    """Write ``poses.txt``: one line of 16 values (row-major ``T_map_lidar``) per image."""
    write_text_atomic(path, format_poses(poses))


def parse_poses(data: bytes, where: str = "poses.txt") -> np.ndarray:
    """(K, 4, 4) float64 from ``poses.txt`` bytes; each line 16 finite numbers ending in 0 0 0 1."""
    flat = _table(data, where, 16, "a row-major 4x4 pose")
    poses = flat.reshape(-1, 4, 4)
    for k, T in enumerate(poses):
        if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
            raise ReleaseError(f"{where}: pose {k + 1}: last row must be 0 0 0 1, got {T[3].tolist()}")
    return poses


def read_poses(path: str | Path) -> np.ndarray:
    return parse_poses(_read(path), str(path))


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotations -> (K, 4) unit quaternions ``qx qy qz qw`` with ``qw >= 0`` (Shepperd).

    numpy only, so the reader needs no scipy; the sign is fixed so equal poses give equal bytes.
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    q = np.empty((len(R), 4))
    tr = np.trace(R, axis1=1, axis2=2)
    diag = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    # per rotation, the largest of 4 qw^2, 4 qx^2, 4 qy^2, 4 qz^2 keeps the division well conditioned
    big = np.argmax(np.column_stack([tr, diag]), axis=1)
    for k in range(len(R)):
        m = R[k]
        if big[k] == 0:
            w = 0.5 * np.sqrt(max(1.0 + tr[k], 0.0))
            q[k] = [(m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w), w]
        else:
            i = int(big[k]) - 1
            j, l = (i + 1) % 3, (i + 2) % 3
            v = np.zeros(3)
            v[i] = 0.5 * np.sqrt(max(1.0 + m[i, i] - m[j, j] - m[l, l], 0.0))
            v[j] = (m[j, i] + m[i, j]) / (4 * v[i])
            v[l] = (m[l, i] + m[i, l]) / (4 * v[i])
            q[k] = [*v, (m[l, j] - m[j, l]) / (4 * v[i])]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """(K, 4) quaternions ``qx qy qz qw`` (normalised here) -> (K, 3, 3) rotations."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1),
    ], axis=1)


def write_poses_tum(path: str | Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """``timestamp tx ty tz qx qy qz qw`` per line (TUM RGB-D); stamps (K,) s, poses (K, 4, 4)."""
    P = np.asarray(poses, dtype=np.float64)
    t = np.asarray(stamps, dtype=np.float64).reshape(-1)
    format_poses(P)  # shape and finiteness checks
    if len(t) != len(P) or not np.all(np.isfinite(t)):
        raise ReleaseError(f"TUM poses need one finite stamp per pose, got {len(t)} for {len(P)}")
    q = rotation_to_quaternion(P[:, :3, :3])
    write_text_atomic(path, "".join(f"{ti:.9f} " + _fmt([*T[:3, 3], *qi], "%.9f") + "\n"
                                    for ti, T, qi in zip(t, P, q, strict=True)))


def parse_poses_tum(data: bytes, where: str = "poses_cam.tum") -> tuple[np.ndarray, np.ndarray]:
    """(stamps (K,) s, poses (K, 4, 4)) of a TUM file; quaternions must be unit length (1e-6)."""
    rows = _table(data, where, 8, "timestamp tx ty tz qx qy qz qw")
    norm = np.linalg.norm(rows[:, 4:], axis=1)
    bad = np.nonzero(np.abs(norm - 1.0) > 1e-6)[0]
    if bad.size:
        raise ReleaseError(f"{where}:{int(bad[0]) + 1}: quaternion norm {norm[bad[0]]:.9f} is not 1")
    P = np.tile(np.eye(4), (len(rows), 1, 1))
    P[:, :3, :3] = quaternion_to_rotation(rows[:, 4:])
    P[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], P


def read_poses_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    return parse_poses_tum(_read(path), str(path))


def write_poses_kitti(path: str | Path, poses: np.ndarray) -> None:
    """12 values a line, the first three rows of each (4, 4) pose, row-major (KITTI odometry)."""
    P = np.asarray(poses, dtype=np.float64)
    format_poses(P)
    write_text_atomic(path, "".join(_fmt(T[:3].reshape(12), "%.9f") + "\n" for T in P))


def parse_poses_kitti(data: bytes, where: str = "poses_cam_kitti.txt") -> np.ndarray:
    """(K, 4, 4) from a KITTI pose file (12 values a line)."""
    flat = _table(data, where, 12, "the first three rows of a 4x4 pose")
    P = np.tile(np.eye(4), (len(flat), 1, 1))
    P[:, :3, :] = flat.reshape(-1, 3, 4)
    return P


def read_poses_kitti(path: str | Path) -> np.ndarray:
    return parse_poses_kitti(_read(path), str(path))


def rotation_problem(T: np.ndarray, atol: float = 1e-6) -> str | None:
    """Why the rotation block of a (4, 4) pose is not a rotation, or None when it is one."""
    R = T[:3, :3]
    if not np.all(np.isfinite(T)):
        return "holds NaN or Inf"
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > atol:
        return f"rotation block is not orthonormal (|R R^T - I| = {err:.3g})"
    if np.linalg.det(R) < 0:
        return "rotation block has determinant -1 (a reflection)"
    return None


# ----------------------------------------------------------------------------------------------
# poses_sigma.txt, times.txt, gnss_prior.txt


def write_poses_sigma(path: str | Path, sigmas: np.ndarray) -> None:
    """sigmas: (K, 2) float64, sigma of position (m) and rotation (deg) per pose (radial, see the module doc)."""
    S = np.asarray(sigmas, dtype=np.float64)
    if S.ndim != 2 or S.shape[1] != 2 or not np.all(np.isfinite(S)) or np.any(S < 0):
        raise ReleaseError(f"pose sigmas must be a (K, 2) array of finite non-negative values, got {S.shape}")
    write_text_atomic(path, "".join(_fmt(row, "%.6f") + "\n" for row in S))


def parse_poses_sigma(data: bytes, where: str = "poses_sigma.txt") -> np.ndarray:
    S = _table(data, where, 2, "sigma_position_m sigma_rotation_deg")
    bad = np.nonzero(np.any(S < 0, axis=1))[0]
    if bad.size:
        raise ReleaseError(f"{where}: line {int(bad[0]) + 1}: a standard deviation cannot be negative")
    return S


def read_poses_sigma(path: str | Path) -> np.ndarray:
    return parse_poses_sigma(_read(path), str(path))


def write_quality(path: str | Path, flagged: np.ndarray, spans: Sequence[Sequence[str]]) -> None:
    """``quality.txt``: per image ``flagged spans``: 1 where the image's sigma exceeds the accuracy bar
    (the graph cannot constrain it that well), 0 otherwise; the kinds of the degraded spans it lies
    in (``imu_gap``, ``lidar_gap``, ``gnss_outage``, ``rejected_submap``), comma-separated, or ``-``."""
    f = np.asarray(flagged, dtype=bool).reshape(-1)
    if len(spans) != len(f):
        raise ReleaseError(f"image quality: {len(f)} flags but {len(spans)} span lists")
    for kinds in spans:
        if any(not re.fullmatch(r"[a-z_]+", k) for k in kinds):
            raise ReleaseError(f"image quality: span kinds must be lower-case words, got {list(kinds)}")
    write_text_atomic(path, "".join(f"{int(x)} {','.join(k) if k else '-'}\n" for x, k in zip(f, spans, strict=True)))


def parse_quality(data: bytes, where: str = "quality.txt") -> tuple[np.ndarray, list[list[str]]]:
    """(flagged (K,) bool, span kinds per image) of a ``quality.txt``."""
    flags: list[bool] = []
    spans: list[list[str]] = []
    for n, line in enumerate(data.decode("utf-8", errors="replace").splitlines(), start=1):
        parts = line.split()
        if len(parts) != 2 or parts[0] not in ("0", "1") or not re.fullmatch(r"-|[a-z_]+(,[a-z_]+)*", parts[1]):
            raise ReleaseError(f"{where}: line {n}: expected 'FLAG SPANS' (0 or 1, then kinds joined by ',' "
                               f"or '-'), got {line!r}")
        flags.append(parts[0] == "1")
        spans.append([] if parts[1] == "-" else parts[1].split(","))
    return np.asarray(flags, dtype=bool), spans


def read_quality(path: str | Path) -> tuple[np.ndarray, list[list[str]]]:
    return parse_quality(_read(path), str(path))


def write_times(path: str | Path, stamps: np.ndarray) -> None:
    """stamps: (K,) float64 seconds on the sensor clock, written with 9 decimals."""
    t = np.asarray(stamps, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(t)):
        raise ReleaseError("image stamps must be finite")
    write_text_atomic(path, "".join(f"{v:.9f}\n" for v in t))


def parse_times(data: bytes, where: str = "times.txt") -> np.ndarray:
    t = _table(data, where, 1, "a stamp in seconds")[:, 0]
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        raise ReleaseError(f"{where}: line {int(bad[0]) + 2}: stamps must increase strictly")
    return t


def read_times(path: str | Path) -> np.ndarray:
    return parse_times(_read(path), str(path))


def write_positions(path: str | Path, positions: np.ndarray) -> None:
    """positions: (K, 3) float64 ENU metres, ``x y z`` per line (``gnss_prior.txt``)."""
    P = np.asarray(positions, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or not np.all(np.isfinite(P)):
        raise ReleaseError(f"positions must be a finite (K, 3) array, got {P.shape}")
    write_text_atomic(path, "".join(_fmt(row, "%.4f") + "\n" for row in P))


def parse_positions(data: bytes, where: str = "gnss_prior.txt") -> np.ndarray:
    return _table(data, where, 3, "x y z in metres")


def read_positions(path: str | Path) -> np.ndarray:
    return parse_positions(_read(path), str(path))


# ----------------------------------------------------------------------------------------------
# patch_index.txt


@dataclass(frozen=True)
class PatchIndexRow:
    """One pairing: image file name, patch file name, patch centre (3,) ENU metres."""

    image: str
    patch: str
    center: tuple[float, float, float]


def write_patch_index(path: str | Path, rows: Sequence[PatchIndexRow]) -> None:
    lines = []
    for r in rows:
        for name in (r.image, r.patch):
            if not SAFE_NAME.match(name):
                raise ReleaseError(f"patch index name {name!r} is not a plain file name")
        lines.append(f"{r.image} {r.patch} {_fmt(r.center, '%.3f')}\n")
    write_text_atomic(path, "".join(lines))


def parse_patch_index(data: bytes, where: str = "patch_index.txt") -> list[PatchIndexRow]:
    """Rows of ``image patch cx cy cz``; names must be plain file names (no folders, no ``..``)."""
    rows = []
    for lineno, toks in _data_lines(_decode(data, where), where):
        if len(toks) != 5:
            raise ReleaseError(f"{where}:{lineno}: needs 5 fields (image patch cx cy cz), got {len(toks)}")
        image, patch = toks[0], toks[1]
        for name in (image, patch):
            if not SAFE_NAME.match(name):
                raise ReleaseError(f"{where}:{lineno}: {name[:60]!r} is not a plain file name "
                                   "(letters, digits, _ . -; no folders)")
        c = _numbers(toks[2:], where, lineno)
        rows.append(PatchIndexRow(image, patch, (c[0], c[1], c[2])))
    return rows


def read_patch_index(path: str | Path) -> list[PatchIndexRow]:
    return parse_patch_index(_read(path), str(path))


# ----------------------------------------------------------------------------------------------
# calib/


@dataclass
class Calibration:
    """Camera calibration at the release resolution.

    width, height: px. K: (3, 3) pinhole intrinsics (pixel centres at integer coordinates, origin
    at the centre of the top-left pixel). distortion_model: ``plumb_bob`` or ``none``; distortion:
    (5,) k1 k2 p1 p2 k3 (OpenCV / ROS ``plumb_bob``), applied to normalised coordinates.
    T_cam_lidar: (4, 4) maps points in the ground LiDAR frame into the camera frame
    (x right, y down, z forward).
    """

    width: int
    height: int
    K: np.ndarray
    distortion_model: str
    distortion: np.ndarray
    T_cam_lidar: np.ndarray


_INTRINSICS_HEADER = """\
# Camera intrinsics at the release image resolution (images/*.jpg are NOT undistorted).
# Pixel coordinates: u right, v down, (0, 0) the centre of the top-left pixel.
# Projection of a point X_cam = (x, y, z) in the camera frame (z forward, metres):
#   a = x / z, b = y / z
#   plumb_bob (OpenCV, ROS): r2 = a^2 + b^2
#     a' = a (1 + k1 r2 + k2 r2^2 + k3 r2^3) + 2 p1 a b + p2 (r2 + 2 a^2)
#     b' = b (1 + k1 r2 + k2 r2^2 + k3 r2^3) + p1 (r2 + 2 b^2) + 2 p2 a b
#   u = fx a' + cx, v = fy b' + cy   (distortion_model none: a' = a, b' = b)
# The full pipeline for an ALS point p_als (ENU) and the image's pose T = T_map_lidar (poses.txt):
#   p_img = P * T_cam_lidar * T^-1 * p_als,  P = K (row K below), then divide by depth.
# Downscaling: fx, fy scaled by the size ratio; cx' = (cx + 0.5) * s - 0.5 (pixel-centre convention).
"""

_EXTRINSIC_HEADER = """\
# T_cam_lidar: 4x4 rigid transform, row-major, one matrix row per line.
# It maps a point in the ground LiDAR frame into the camera frame: X_cam = T_cam_lidar * X_lidar.
# Camera frame: x right, y down, z forward (optical axis). LiDAR frame: the frame of poses.txt.
# With T = T_map_lidar from poses.txt: X_cam = T_cam_lidar * T^-1 * X_map (homogeneous, metres).
"""


def write_calibration(calib_dir: str | Path, calib: Calibration) -> None:
    """Write ``intrinsics.txt`` and ``T_cam_lidar.txt`` into ``calib_dir``."""
    d = Path(calib_dir)
    K = np.asarray(calib.K, dtype=np.float64)
    lines = [
        _INTRINSICS_HEADER,
        f"width {int(calib.width)}\n",
        f"height {int(calib.height)}\n",
        f"fx {_fmt([K[0, 0]], '%.6f')}\n",
        f"fy {_fmt([K[1, 1]], '%.6f')}\n",
        f"cx {_fmt([K[0, 2]], '%.6f')}\n",
        f"cy {_fmt([K[1, 2]], '%.6f')}\n",
        f"K {_fmt(K.reshape(9), '%.6f')}\n",
        f"distortion_model {calib.distortion_model}\n",
        f"distortion {_fmt(np.asarray(calib.distortion, dtype=float), '%.9f')}\n",
    ]
    write_text_atomic(d / "intrinsics.txt", "".join(lines))
    T = np.asarray(calib.T_cam_lidar, dtype=np.float64)
    write_text_atomic(d / "T_cam_lidar.txt", _EXTRINSIC_HEADER + "".join(_fmt(r, "%.9f") + "\n" for r in T))


def parse_intrinsics(data: bytes, where: str = "calib/intrinsics.txt") -> dict[str, object]:
    keys: dict[str, object] = {}
    for lineno, toks in _data_lines(_decode(data, where), where):
        key, vals = toks[0], toks[1:]
        if key in keys:
            raise ReleaseError(f"{where}:{lineno}: key {key!r} given twice")
        if key == "distortion_model":
            if vals not in (["plumb_bob"], ["none"]):
                raise ReleaseError(f"{where}:{lineno}: distortion_model must be plumb_bob or none")
            keys[key] = vals[0]
            continue
        want = {"width": 1, "height": 1, "fx": 1, "fy": 1, "cx": 1, "cy": 1, "K": 9, "distortion": 5}.get(key)
        if want is None:
            raise ReleaseError(f"{where}:{lineno}: unknown key {key[:40]!r}")
        if len(vals) != want:
            raise ReleaseError(f"{where}:{lineno}: {key} needs {want} value(s), got {len(vals)}")
        nums = _numbers(vals, where, lineno)
        keys[key] = nums[0] if want == 1 else np.asarray(nums)
    missing = [k for k in ("width", "height", "K", "distortion_model", "distortion") if k not in keys]
    if missing:
        raise ReleaseError(f"{where}: missing key(s) {', '.join(missing)}")
    for k in ("width", "height"):
        v = float(keys[k])  # type: ignore[arg-type]
        if v != int(v) or v < 1:
            raise ReleaseError(f"{where}: {k} must be a positive whole number of pixels, got {v}")
    return keys


def read_calibration(calib_dir: str | Path) -> Calibration:
    d = Path(calib_dir)
    where = str(d / "intrinsics.txt")
    k = parse_intrinsics(_read(d / "intrinsics.txt"), where)
    K = np.asarray(k["K"]).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] or K[2, 0]:
        raise ReleaseError(f"{where}: K must be [fx s cx; 0 fy cy; 0 0 1] with positive focal lengths")
    twhere = str(d / "T_cam_lidar.txt")
    T = _table(_read(d / "T_cam_lidar.txt"), twhere, 4, "one row of the 4x4 matrix")
    if T.shape != (4, 4):
        raise ReleaseError(f"{twhere}: needs 4 rows of 4 values, got {T.shape[0]} rows")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9) or rotation_problem(T):
        raise ReleaseError(f"{twhere}: not a rigid transform ({rotation_problem(T) or 'last row not 0 0 0 1'})")
    return Calibration(int(float(k["width"])), int(float(k["height"])), K,  # type: ignore[arg-type]
                       str(k["distortion_model"]), np.asarray(k["distortion"], dtype=float), T)


# ----------------------------------------------------------------------------------------------
# ALS patches


@dataclass
class PatchPoints:
    """The points of one ALS patch, as released.

    points: (N, 3) float64 metres, city ENU (map) frame. classification: (N,) uint8 ASPRS classes.
    intensity: (N,) uint16; return_number, number_of_returns: (N,) uint8, as in the source tiles
    (0 where a source carries none). crs_wkt: the map frame's WKT2 from the LAS header, or None.
    """

    points: np.ndarray
    classification: np.ndarray
    intensity: np.ndarray
    return_number: np.ndarray
    number_of_returns: np.ndarray
    crs_wkt: str | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _column(values: np.ndarray | None, n: int, dtype: type, name: str, path: str | Path, hi: int) -> np.ndarray:
    if values is None:
        return np.zeros(n, dtype)
    a = np.asarray(values)
    if a.shape != (n,):
        raise ReleaseError(f"{path}: {name} needs shape ({n},), got {a.shape}")
    if n and (a.min() < 0 or a.max() > hi):
        raise ReleaseError(f"{path}: {name} must lie in [0, {hi}], got [{a.min()}, {a.max()}]")
    return a.astype(dtype)


def write_patch(path: str | Path, points_enu: np.ndarray, classification: np.ndarray, *,
                intensity: np.ndarray | None = None, return_number: np.ndarray | None = None,
                number_of_returns: np.ndarray | None = None, crs_wkt: str | None = None) -> None:
    """Write an ALS patch as LAS 1.4 point format 6 (``.laz``: compressed), millimetre scale, atomically.

    points_enu: (N, 3) float64, metres, city ENU frame. classification: (N,) uint8 ASPRS classes.
    intensity (N,) uint16, return_number and number_of_returns (N,) 0..15: the source tiles' values
    (zeros when None). crs_wkt: the map frame's WKT2 (``agloc.geo.enu_crs_wkt2``), stored as an
    OGC WKT VLR with the header's WKT bit set, so laspy's ``parse_crs()``, PDAL and QGIS place the
    patch. The header's creation date is fixed, so the same points give the same bytes.
    """
    import io

    import laspy

    pts = np.asarray(points_enu, dtype=np.float64)
    cls = np.asarray(classification).astype(np.uint8)
    if pts.ndim != 2 or pts.shape[1] != 3 or cls.shape != (pts.shape[0],):
        raise ReleaseError(f"{path}: patch needs (N, 3) points and (N,) classes, got {pts.shape}, {cls.shape}")
    n = len(pts)
    inten = _column(intensity, n, np.uint16, "intensity", path, 65535)
    ret = _column(return_number, n, np.uint8, "return_number", path, 15)
    nret = _column(number_of_returns, n, np.uint8, "number_of_returns", path, 15)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(pts.min(axis=0)) if len(pts) else np.zeros(3)
    header.creation_date = _LAS_DATE
    header.generating_software = "agloc"
    if crs_wkt is not None:
        from pyproj import CRS
        from pyproj.exceptions import CRSError

        try:
            CRS.from_wkt(crs_wkt)
        except CRSError as exc:
            raise ReleaseError(f"{path}: the map frame's WKT does not parse: {exc}") from None
        # the text itself (laspy's add_crs would re-serialise it), so the patch, release.json and
        # STAC carry the same string; point format 6 requires the WKT bit with a WKT VLR
        header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(crs_wkt))
        header.global_encoding.wkt = True
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    las.classification = cls
    las.intensity = inten
    las.return_number = ret
    las.number_of_returns = nret
    buf = io.BytesIO()
    las.write(buf, do_compress=Path(path).suffix.lower() == ".laz")
    write_bytes_atomic(path, buf.getvalue())


def read_patch_points(path: str | Path) -> PatchPoints:
    """Every released field of a patch; ReleaseError naming the file if it does not open.

    Needs laspy (and lazrs for ``.laz``) only; the WKT is the VLR's text, not parsed (no pyproj).
    """
    import laspy

    from agloc.errors import TileError
    from agloc.io.las import check_las_header

    p = Path(path)
    try:
        # a hostile header claiming more points than the file holds is refused before allocation
        check_las_header(p, allow_empty=True)
    except TileError as exc:
        raise ReleaseError(f"{p}: does not open as LAS/LAZ: {str(exc).split(': ', 1)[-1]}") from None
    try:
        las = laspy.read(p)
        pts = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
        out = PatchPoints(pts, np.asarray(las.classification, dtype=np.uint8),
                          np.asarray(las.intensity, dtype=np.uint16),
                          np.asarray(las.return_number, dtype=np.uint8),
                          np.asarray(las.number_of_returns, dtype=np.uint8))
        for vlr in las.header.vlrs:
            if type(vlr).__name__ == "WktCoordinateSystemVlr":
                out.crs_wkt = str(vlr.string).rstrip("\x00")
    except FileNotFoundError:
        raise ReleaseError(f"{p}: patch file missing") from None
    except Exception as exc:  # laspy raises many types on corrupt data; all mean "not a LAS file"
        raise ReleaseError(f"{p}: does not open as LAS/LAZ: {type(exc).__name__}: {exc}") from None
    return out


def read_patch(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(points_enu (N, 3) float64, classification (N,) uint8) of a patch; ReleaseError if it does not open."""
    pp = read_patch_points(path)
    return pp.points, pp.classification


# ----------------------------------------------------------------------------------------------
# splits/ and benchmark submissions: lines keyed by ``city/sequence/image`` (image without .jpg)

KEY = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}/[A-Za-z0-9][A-Za-z0-9_.-]{0,127}/[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


def item_key(city: str, sequence: str, image: str) -> str:
    """``city/sequence/stem``: the key of an image (or its paired patch) in splits and submissions."""
    stem = image[:-4] if image.endswith(".jpg") else image
    return f"{city}/{sequence}/{stem}"


def _check_key(tok: str, where: str, lineno: int) -> str:
    if not KEY.match(tok):
        raise ReleaseError(f"{where}:{lineno}: {tok[:80]!r} is not a key of the form city/sequence/image")
    return tok


def write_keyed_positions(path: str | Path, keys: Sequence[str], positions: np.ndarray) -> None:
    """``key x y z`` per line; positions (K, 3) float64 ENU metres."""
    P = np.asarray(positions, dtype=np.float64).reshape(len(keys), 3)
    write_text_atomic(path, "".join(f"{k} {_fmt(p, '%.4f')}\n" for k, p in zip(keys, P, strict=True)))


def parse_keyed_positions(data: bytes, where: str) -> tuple[list[str], np.ndarray]:
    keys, rows = [], []
    for lineno, toks in _data_lines(_decode(data, where), where):
        if len(toks) != 4:
            raise ReleaseError(f"{where}:{lineno}: needs 4 fields (key x y z), got {len(toks)}")
        keys.append(_check_key(toks[0], where, lineno))
        rows.append(_numbers(toks[1:], where, lineno))
    if len(set(keys)) != len(keys):
        raise ReleaseError(f"{where}: a key is listed twice")
    return keys, np.asarray(rows, dtype=np.float64).reshape(len(rows), 3)


def read_keyed_positions(path: str | Path) -> tuple[list[str], np.ndarray]:
    return parse_keyed_positions(_read(path), str(path))


def write_key_lists(path: str | Path, rows: Sequence[tuple[str, Sequence[str]]]) -> None:
    """``key other1 other2 ...`` per line (positives per query; a ranking per query)."""
    write_text_atomic(path, "".join(" ".join([k, *others]) + "\n" for k, others in rows))


def parse_key_lists(data: bytes, where: str) -> list[tuple[str, list[str]]]:
    rows = []
    seen: set[str] = set()
    for lineno, toks in _data_lines(_decode(data, where), where):
        key = _check_key(toks[0], where, lineno)
        if key in seen:
            raise ReleaseError(f"{where}:{lineno}: query {key!r} listed twice")
        seen.add(key)
        rows.append((key, [_check_key(t, where, lineno) for t in toks[1:]]))
    return rows


def read_key_lists(path: str | Path) -> list[tuple[str, list[str]]]:
    return parse_key_lists(_read(path), str(path))


_NAME = re.compile(r"^(-|[A-Za-z0-9][A-Za-z0-9_.-]{0,127})$")


def write_keyed_names(path: str | Path, keys: Sequence[str], names: Sequence[str]) -> None:
    """``key name`` per line (``splits/<split>/regions.txt``: the held-out region of each query, ``-`` for none)."""
    write_text_atomic(path, "".join(f"{k} {n}\n" for k, n in zip(keys, names, strict=True)))


def parse_keyed_names(data: bytes, where: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for lineno, toks in _data_lines(_decode(data, where), where):
        if len(toks) != 2:
            raise ReleaseError(f"{where}:{lineno}: needs 2 fields (key name), got {len(toks)}")
        key = _check_key(toks[0], where, lineno)
        if not _NAME.match(toks[1]):
            raise ReleaseError(f"{where}:{lineno}: {toks[1][:80]!r} is not a region name")
        if key in out:
            raise ReleaseError(f"{where}:{lineno}: {key!r} listed twice")
        out[key] = toks[1]
    return out


def read_keyed_names(path: str | Path) -> dict[str, str]:
    return parse_keyed_names(_read(path), str(path))


def parse_keyed_poses(data: bytes, where: str) -> dict[str, np.ndarray]:
    """``key`` + 16 row-major values of ``T_map_lidar`` per line -> {key: (4, 4)}."""
    out: dict[str, np.ndarray] = {}
    for lineno, toks in _data_lines(_decode(data, where), where):
        if len(toks) != 17:
            raise ReleaseError(f"{where}:{lineno}: needs 17 fields (key and 16 pose values), got {len(toks)}")
        key = _check_key(toks[0], where, lineno)
        if key in out:
            raise ReleaseError(f"{where}:{lineno}: image {key!r} listed twice")
        T = np.asarray(_numbers(toks[1:], where, lineno)).reshape(4, 4)
        why = rotation_problem(T, atol=1e-4)
        if why or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
            raise ReleaseError(f"{where}:{lineno}: not a rigid pose ({why or 'last row not 0 0 0 1'})")
        out[key] = T
    return out


def read_keyed_poses(path: str | Path) -> dict[str, np.ndarray]:
    return parse_keyed_poses(_read(path), str(path))


def read_sequence_images(seq_dir: str | Path) -> tuple[list[str], np.ndarray]:
    """(image stems, (K, 4, 4) ``T_map_lidar``) of a released sequence folder, from
    ``patch_index.txt`` (the image order) and ``poses.txt``, checked to agree on the count."""
    base = Path(seq_dir)
    rows = read_patch_index(base / "patch_index.txt")
    poses = read_poses(base / "poses.txt")
    if len(rows) != len(poses):
        raise ReleaseError(f"{base}: patch_index.txt and poses.txt disagree on the image count")
    return [r.image.removesuffix(".jpg") for r in rows], poses


# ----------------------------------------------------------------------------------------------
# release.json and latest.json

RELEASE_FORMAT = "agloc-release"
MAX_RELEASE_JSON_BYTES = 16 * 1024 * 1024
SEMVER = re.compile(r"^\d+\.\d+\.\d+$")
"""A release version: MAJOR.MINOR.PATCH."""


def load_release_json(data: bytes, where: str) -> JsonObject:
    """The document of a ``release.json``, checked as every reader needs it: at most
    ``MAX_RELEASE_JSON_BYTES``, UTF-8 JSON, an object of format ``agloc-release`` with a MAJOR.MINOR.PATCH
    ``version``. The one check of the verifier, the publisher and the dataset reader."""
    if len(data) > MAX_RELEASE_JSON_BYTES:
        raise ReleaseError(f"{where}: larger than {MAX_RELEASE_JSON_BYTES} bytes")
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReleaseError(f"{where}: not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != RELEASE_FORMAT:
        raise ReleaseError(f"{where}: not an agloc release.json (format must be {RELEASE_FORMAT!r})")
    if not isinstance(doc.get("version"), str) or not SEMVER.match(doc["version"]):
        raise ReleaseError(f"{where}: version must be MAJOR.MINOR.PATCH")
    return doc


def pointer_version(data: bytes, where: str) -> str:
    """The version a publish target's ``latest.json`` points to, checked MAJOR.MINOR.PATCH."""
    try:
        v = json.loads(data.decode("utf-8"))["version"]
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise ReleaseError(f"{where}: not a valid pointer") from None
    if not isinstance(v, str) or not SEMVER.match(v):
        raise ReleaseError(f"{where}: version {str(v)[:40]!r} is not MAJOR.MINOR.PATCH")
    return v
