"""NovAtel SPAN-CPT reference trajectories as UrbanNav ships them (Inertial Explorer text export).

The UrbanNav ground-truth files (``UrbanNav_TST_GT_raw.txt`` and siblings) are whitespace-separated
text: one line of column names, one line of units, then one line per epoch::

    UTCTime Week GPSTime Latitude Longitude H-Ell VelBdyX VelBdyY VelBdyZ AccBdyX AccBdyY AccBdyZ Roll Pitch Heading Q
    (sec) (weeks) (sec) (+/-D M S) (+/-D M S) (m) (m/s) (m/s) (m/s) (m/s^2) (m/s^2) (m/s^2) (deg) (deg) (deg)
    1621218775.00 2158 95593.00 22 18 04.31949 114 10 44.60559 3.472 ... 1

``Latitude`` and ``Longitude`` take three tokens each (signed degrees, minutes, seconds), so a
full UrbanNav row has 20 tokens. Velocities and accelerations are in the SPAN body frame (x right,
y forward, z up); roll, pitch and heading are degrees, heading clockwise from north. ``Q`` is the
Inertial Explorer quality number (1 best ... 6 worst).

Columns are found by the names in the header line, so files without the velocity columns, or with
agloc's extra ``SDEast SDNorth SDHeight`` columns (1-sigma position, m, written after ``Q``),
read the same. Lines before the names line (an Inertial Explorer project preamble) are skipped.

Time: GPS week and seconds of week are converted to unix seconds with the GPS epoch 1980-01-06
and a fixed GPS-UTC offset (``leap_seconds``, 18 s since 2017-01-01). When the file also has the
``UTCTime`` column it must agree with that conversion, which catches a wrong leap-second count.

Every malformed file raises ``BagError`` (the error of all sensor-stream inputs) naming the file,
the line and the broken rule.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from agloc.errors import BagError
from agloc.sensors.data import InsSolution

GPS_EPOCH_UNIX = 315964800.0
"""Unix time of the GPS epoch, 1980-01-06 00:00:00 UTC, s."""

GPS_UTC_LEAP_SECONDS = 18
"""GPS time minus UTC since 2017-01-01, s (UrbanNav 2019-2021, UrbanLoco 2019, WHU-Helmet 2023)."""

SECONDS_PER_WEEK = 604800.0

_MAX_FILE_BYTES = 512 * 1024 * 1024
_MAX_PREAMBLE_LINES = 200
_UTC_TOLERANCE_S = 0.02

# Inertial Explorer quality numbers and the upper end of their 3D position accuracy ranges, m.
_QUALITY_SIGMA_M = {1: 0.15, 2: 0.4, 3: 1.0, 4: 2.0, 5: 5.0, 6: 10.0}

_NAMES_SPAN = ("UTCTime", "Week", "GPSTime", "Latitude", "Longitude", "H-Ell")
_VEL = ("VelBdyX", "VelBdyY", "VelBdyZ")
_ACC = ("AccBdyX", "AccBdyY", "AccBdyZ")
_ATT = ("Roll", "Pitch", "Heading")
_STD = ("SDEast", "SDNorth", "SDHeight")
_UNITS = {"UTCTime": "(sec)", "Week": "(weeks)", "GPSTime": "(sec)", "Latitude": "(+/-D M S)",
          "Longitude": "(+/-D M S)", "H-Ell": "(m)", "VelBdyX": "(m/s)", "VelBdyY": "(m/s)",
          "VelBdyZ": "(m/s)", "AccBdyX": "(m/s^2)", "AccBdyY": "(m/s^2)", "AccBdyZ": "(m/s^2)",
          "Roll": "(deg)", "Pitch": "(deg)", "Heading": "(deg)", "Q": "()", "SDEast": "(m)",
          "SDNorth": "(m)", "SDHeight": "(m)"}
_WIDTH = {"Latitude": 3, "Longitude": 3}


def gps_to_unix(week: np.ndarray | float, seconds_of_week: np.ndarray | float,
                leap_seconds: int = GPS_UTC_LEAP_SECONDS) -> np.ndarray:
    """GPS week and seconds of week -> unix seconds (UTC), float64."""
    w = np.asarray(week, dtype=np.float64)
    s = np.asarray(seconds_of_week, dtype=np.float64)
    return GPS_EPOCH_UNIX + w * SECONDS_PER_WEEK + s - float(leap_seconds)


def unix_to_gps(stamps: np.ndarray | float, leap_seconds: int = GPS_UTC_LEAP_SECONDS) -> tuple[np.ndarray, np.ndarray]:
    """Unix seconds (UTC) -> (GPS week (int64), seconds of week (float64))."""
    gps = np.asarray(stamps, dtype=np.float64) - GPS_EPOCH_UNIX + float(leap_seconds)
    week = np.floor(gps / SECONDS_PER_WEEK)
    return week.astype(np.int64), gps - week * SECONDS_PER_WEEK


def R_enu_body(rpy_deg: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations of SPAN body vectors (x right, y forward, z up) into local ENU.

    rpy_deg: (N, 3) roll, pitch, heading in degrees (heading clockwise from north). NovAtel's
    order: R = Rz(-heading) Rx(pitch) Ry(roll).
    """
    a = np.radians(np.asarray(rpy_deg, dtype=np.float64).reshape(-1, 3))
    cr, sr = np.cos(a[:, 0]), np.sin(a[:, 0])
    cp, sp = np.cos(a[:, 1]), np.sin(a[:, 1])
    cy, sy = np.cos(-a[:, 2]), np.sin(-a[:, 2])
    R = np.empty((a.shape[0], 3, 3))
    R[:, 0, 0] = cy * cr - sy * sp * sr
    R[:, 0, 1] = -sy * cp
    R[:, 0, 2] = cy * sr + sy * sp * cr
    R[:, 1, 0] = sy * cr + cy * sp * sr
    R[:, 1, 1] = cy * cp
    R[:, 1, 2] = sy * sr - cy * sp * cr
    R[:, 2, 0] = -cp * sr
    R[:, 2, 1] = sp
    R[:, 2, 2] = cp * cr
    return R


# --------------------------------------------------------------------------------------------
# reading


def _dms(tokens: list[str], where: str) -> float:
    d_txt, m_txt, s_txt = tokens
    d, m, s = float(d_txt), float(m_txt), float(s_txt)
    if not (d == int(d) and 0 <= m < 60 and m == int(m) and 0 <= s < 60 + 1e-6):
        raise BagError(f"{where}: '{' '.join(tokens)}' is not degrees minutes seconds "
                       "(integer degrees, minutes 0-59, seconds 0-60)")
    neg = d_txt.strip().startswith("-")
    value = abs(d) + m / 60.0 + s / 3600.0
    return -value if neg else value


def _header_columns(names: list[str], where: str) -> dict[str, int]:
    """Token index of each named column (Latitude/Longitude span three tokens)."""
    missing = [n for n in ("Week", "GPSTime", "Latitude", "Longitude", "H-Ell", *_ATT) if n not in names]
    if missing:
        raise BagError(f"{where}: SPAN header lacks column(s) {', '.join(missing)}; "
                       f"expected at least: Week GPSTime Latitude Longitude H-Ell Roll Pitch Heading")
    if len(set(names)) != len(names):
        raise BagError(f"{where}: SPAN header names a column twice")
    cols: dict[str, int] = {}
    i = 0
    for n in names:
        cols[n] = i
        i += _WIDTH.get(n, 1)
    cols["_ntok"] = i
    return cols


def parse_span_file(path: str | Path, *, leap_seconds: int = GPS_UTC_LEAP_SECONDS) -> InsSolution:
    """Read a SPAN-CPT text file into an ``InsSolution`` (stamps unix seconds, UTC).

    Returns lat, lon (deg), h (m ellipsoidal), rpy_deg (roll, pitch, heading), vel_enu (m/s,
    rotated from the body velocities; None without VelBdy columns) and std_enu (m, from the
    SD columns, else the upper bound of the Q quality range, else None). Epochs must have
    strictly increasing time.
    """
    p = Path(path)
    where = str(p)
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise BagError(f"{where}: cannot read SPAN file: {exc.strerror or exc}") from None
    if size > _MAX_FILE_BYTES:
        raise BagError(f"{where}: SPAN file is {size} bytes, over the {_MAX_FILE_BYTES}-byte limit")
    try:
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise BagError(f"{where}: SPAN file is not UTF-8/ASCII text") from None
    except OSError as exc:
        raise BagError(f"{where}: cannot read SPAN file: {exc.strerror or exc}") from None

    lines = text.splitlines()
    cols: dict[str, int] | None = None
    start = 0
    for i, line in enumerate(lines[: _MAX_PREAMBLE_LINES]):
        toks = line.split()
        if "GPSTime" in toks:
            cols = _header_columns(toks, f"{where}:{i + 1}")
            start = i + 1
            break
    if cols is None:
        raise BagError(f"{where}: no SPAN header line (a line naming 'GPSTime' and the other columns) "
                       f"in the first {_MAX_PREAMBLE_LINES} lines")
    ntok = cols["_ntok"]

    rows: list[list[float]] = []
    for i in range(start, len(lines)):
        toks = lines[i].split()
        if not toks or toks[0].startswith("("):
            continue
        lw = f"{where}:{i + 1}"
        if len(toks) != ntok:
            raise BagError(f"{lw}: {len(toks)} values, the header's columns need {ntok}")
        try:
            vals = [float(t) for t in toks]
        except ValueError:
            raise BagError(f"{lw}: a value is not a number") from None
        if not all(math.isfinite(v) for v in vals):
            raise BagError(f"{lw}: NaN or Inf value")
        lat = _dms(toks[cols["Latitude"]:cols["Latitude"] + 3], lw)
        lon = _dms(toks[cols["Longitude"]:cols["Longitude"] + 3], lw)
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise BagError(f"{lw}: latitude {lat} / longitude {lon} out of range")
        week, sow = vals[cols["Week"]], vals[cols["GPSTime"]]
        if week != int(week) or not (0 <= week < 10000) or not (0.0 <= sow < SECONDS_PER_WEEK + 1.0):
            raise BagError(f"{lw}: GPS week {week} / seconds of week {sow} out of range")
        row = [week, sow, lat, lon, vals[cols["H-Ell"]]]
        row += [vals[cols[n]] for n in _ATT]
        row.append(vals[cols["UTCTime"]] if "UTCTime" in cols else math.nan)
        row += [vals[cols[n]] for n in _VEL] if all(n in cols for n in _VEL) else [math.nan] * 3
        row += [vals[cols[n]] for n in _STD] if all(n in cols for n in _STD) else [math.nan] * 3
        row.append(vals[cols["Q"]] if "Q" in cols else math.nan)
        rows.append(row)
    if not rows:
        raise BagError(f"{where}: SPAN file has a header but no epochs")

    a = np.asarray(rows, dtype=np.float64)
    stamps = gps_to_unix(a[:, 0], a[:, 1], leap_seconds)
    if "UTCTime" in cols:
        bad = np.flatnonzero(np.abs(a[:, 8] - stamps) > _UTC_TOLERANCE_S)
        if bad.size:
            k = int(bad[0])
            raise BagError(f"{where}: epoch {k + 1}: UTCTime {a[k, 8]:.3f} disagrees with GPS week/seconds "
                           f"converted with {leap_seconds} leap seconds ({stamps[k]:.3f}); "
                           "pass the right leap_seconds")
    dt = np.diff(stamps)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0])
        raise BagError(f"{where}: epoch {k + 2} does not come after epoch {k + 1} "
                       "(times must be strictly increasing)")
    rpy = a[:, 5:8].copy()
    vel = None
    if all(n in cols for n in _VEL):
        vel = np.einsum("nij,nj->ni", R_enu_body(rpy), a[:, 9:12])
    std = None
    if all(n in cols for n in _STD):
        std = a[:, 12:15].copy()
        if np.any(std < 0):
            raise BagError(f"{where}: negative standard deviation in SDEast/SDNorth/SDHeight")
    elif "Q" in cols:
        q = a[:, 15]
        if np.any((q != np.round(q)) | (q < 1) | (q > 6)):
            raise BagError(f"{where}: quality number Q must be an integer 1-6")
        sig = np.array([_QUALITY_SIGMA_M[int(v)] for v in q])
        std = np.repeat(sig[:, None], 3, axis=1)
    return InsSolution(stamps=stamps, lat=a[:, 2].copy(), lon=a[:, 3].copy(), h=a[:, 4].copy(),
                       rpy_deg=rpy, vel_enu=vel, std_enu=std)


# --------------------------------------------------------------------------------------------
# writing


def _fmt_dms(value: float) -> str:
    """Signed degrees, minutes, seconds with 5 decimals (1e-5 arcsec ~ 0.3 mm), carries handled."""
    units = round(abs(value) * 3600.0 * 1e5)
    d, rem = divmod(units, 3600 * 100000)
    m, s = divmod(rem, 60 * 100000)
    sign = "-" if value < 0 and units > 0 else ""
    return f"{sign}{d} {m:02d} {s // 100000:02d}.{s % 100000:05d}"


def _quality(std: np.ndarray) -> np.ndarray:
    worst = np.max(std, axis=1)
    q = np.full(worst.shape, 6, dtype=np.int64)
    for k in sorted(_QUALITY_SIGMA_M, reverse=True):
        q[worst <= _QUALITY_SIGMA_M[k]] = k
    return q


def _check_ins(ins: InsSolution, where: str) -> int:
    n = len(ins)
    shapes = {"lat": ins.lat.shape, "lon": ins.lon.shape, "h": ins.h.shape}
    if any(s != (n,) for s in shapes.values()) or ins.rpy_deg.shape != (n, 3):
        raise BagError(f"{where}: InsSolution arrays disagree in length (stamps {n}, {shapes}, "
                       f"rpy_deg {ins.rpy_deg.shape})")
    for name, arr in (("vel_enu", ins.vel_enu), ("std_enu", ins.std_enu)):
        if arr is not None and arr.shape != (n, 3):
            raise BagError(f"{where}: InsSolution.{name} has shape {arr.shape}, needs ({n}, 3)")
    arrays = [ins.stamps, ins.lat, ins.lon, ins.h, ins.rpy_deg]
    arrays += [a for a in (ins.vel_enu, ins.std_enu) if a is not None]
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise BagError(f"{where}: InsSolution holds NaN or Inf")
    if n == 0:
        raise BagError(f"{where}: InsSolution is empty; a SPAN file needs at least one epoch")
    if np.any(np.diff(ins.stamps) <= 0):
        raise BagError(f"{where}: InsSolution stamps must be strictly increasing")
    return n


def write_span_file(path: str | Path, ins: InsSolution, *, leap_seconds: int = GPS_UTC_LEAP_SECONDS) -> None:
    """Write ``ins`` as a SPAN-CPT text file in the UrbanNav layout, atomically (temp file, rename).

    Columns: UTCTime Week GPSTime Latitude Longitude H-Ell, then VelBdyX..Z AccBdyX..Z when
    ``ins.vel_enu`` is set (body velocities rotated from ENU; accelerations differentiated from
    them, zero for a single epoch), Roll Pitch Heading, then Q SDEast SDNorth SDHeight when
    ``ins.std_enu`` is set (Q from the worst axis via the Inertial Explorer quality ranges).
    """
    p = Path(path)
    n = _check_ins(ins, str(p))
    stamps = np.asarray(ins.stamps, dtype=np.float64)
    week, sow = unix_to_gps(stamps, leap_seconds)
    names = list(_NAMES_SPAN)
    has_vel = ins.vel_enu is not None
    has_std = ins.std_enu is not None
    if has_vel:
        names += [*_VEL, *_ACC]
    names += list(_ATT)
    if has_std:
        names += ["Q", *_STD]
    R = R_enu_body(ins.rpy_deg)
    if ins.vel_enu is not None:
        v_body = np.einsum("nji,nj->ni", R, np.asarray(ins.vel_enu, dtype=np.float64))
        a_body = np.gradient(v_body, stamps, axis=0) if n > 1 else np.zeros_like(v_body)
    lines = [" ".join(names), " ".join(_UNITS[c] for c in names)]
    for i in range(n):
        parts = [f"{stamps[i]:.6f}", f"{int(week[i])}", f"{sow[i]:.6f}", _fmt_dms(float(ins.lat[i])),
                 _fmt_dms(float(ins.lon[i])), f"{float(ins.h[i]):.4f}"]
        if has_vel:
            parts += [f"{x:.4f}" for x in v_body[i]] + [f"{x:.4f}" for x in a_body[i]]
        parts += [f"{float(x):.10f}" for x in ins.rpy_deg[i]]
        if ins.std_enu is not None:
            std = np.asarray(ins.std_enu, dtype=np.float64)
            parts += [str(int(_quality(std[i:i + 1])[0]))] + [f"{x:.4f}" for x in std[i]]
        lines.append(" ".join(parts))
    from agloc.io.atomic import write_text_atomic

    write_text_atomic(p, "\n".join(lines) + "\n", encoding="ascii")
