"""What an operator reads after a build: a sequence report and a release summary, as Markdown.

The Prefect UI shows Markdown artifacts but cannot open ``file://`` links to the worker's disk,
so plots are embedded as small PNG data URIs. The text is built here, without Prefect, so tests
and other front ends (the CLI, a notebook) get the same report.
"""

from __future__ import annotations

import base64
import io
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agloc.build.records import LoopRecord, RegistrationRecord
from agloc.redact import redact
from agloc.types import JsonObject

if TYPE_CHECKING:
    from agloc.als.tiles import TileEntry
    from agloc.build.summaries import AlsSummary, GraphSummary, IngestSummary, OdometrySummary, SequenceResult
    from agloc.release.package import SequenceSummary
    from agloc.release.storage import PublishReport
    from agloc.release.tree import VerifyReport

MAX_EMBED_PX = 720
"""Longest side of an embedded plot: readable in the UI, ~50-150 kB a plot."""


def embed_png(path: str | Path, max_px: int = MAX_EMBED_PX) -> str:
    """``data:image/png;base64,...`` of a plot, downscaled so its longest side is at most ``max_px``."""
    from PIL import Image

    with Image.open(path) as src:
        im: Image.Image = src.convert("RGB") if src.mode not in ("RGB", "L") else src.copy()
    scale = max_px / max(im.size)
    if scale < 1.0:
        im = im.resize((max(1, round(im.size[0] * scale)), max(1, round(im.size[1] * scale))),
                       Image.Resampling.LANCZOS)
    if im.mode == "RGB":  # plots have few colours: a palette PNG is a third of the size
        im = im.quantize(colors=128)
    buf = io.BytesIO()
    im.save(buf, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _f(value: Any, fmt: str = ".4f") -> str:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return "-"
    return "-" if math.isnan(v) else format(v, fmt)


def accuracy_rows(accuracy: JsonObject) -> list[str]:
    """Markdown table rows of position and rotation error (mean, median, p95 if present, max, rmse)."""
    rows = ["| metric | mean | median | max | rmse |", "|---|---|---|---|---|"]
    for name in ("position_error_m", "rotation_error_deg"):
        m = accuracy.get(name, {})
        rows.append(f"| {name} | {_f(m.get('mean'))} | {_f(m.get('median'))} | {_f(m.get('max'))} | "
                    f"{_f(m.get('rmse'))} |")
    return rows


def sequence_report(city: str, sequence: str, ing: IngestSummary, als: AlsSummary, odo: OdometrySummary,
                    regs: list[RegistrationRecord], loops: list[LoopRecord], graph: GraphSummary,
                    pkg: SequenceSummary, accuracy: JsonObject | None, timings: dict[str, float],
                    *, embed_plots: bool = True) -> str:
    """The build report of one sequence: inputs, what each stage found, accuracy with plots, timings."""
    lines = [f"# {city} / {sequence}", "",
             f"- bag: {ing.length_m:.0f} m, {ing.camera_frames} camera frames, "
             f"{ing.gnss_fixes} GNSS fixes ({ing.gnss_no_fix} NO_FIX dropped)",
             f"- ALS: {als.tiles} tiles, {als.points} points, {als.facade_points} completed façade points",
             f"- odometry: {odo.keyframes} keyframes",
             f"- registration: {sum(r.accepted for r in regs)}/{len(regs)} submaps accepted",
             f"- loops: {sum(lp.accepted for lp in loops)}/{len(loops)} accepted",
             f"- graph: {graph.iterations} LM iterations, error {graph.initial_error:.4g} -> "
             f"{graph.final_error:.4g}",
             f"- released: {pkg.n_images} images, {pkg.n_patches} ALS patches, {pkg.n_pairs} image-ALS pairs", ""]
    if accuracy:
        lines += ["## Accuracy against the reference", "", *accuracy_rows(accuracy)]
        cp = accuracy.get("checkpoint_error_m")
        if cp:
            lines.append(f"\nCheckpoint error (m): avg {cp['avg']:.3f}, min {cp['min']:.3f}, max {cp['max']:.3f}")
        for png in accuracy.get("plots", []):
            p = Path(png)
            if embed_plots and p.is_file():
                lines.append(f"\n![{p.stem}]({embed_png(p)})")
            else:
                lines.append(f"\n- plot `{p.name}` (in the build's work folder, evaluation/)")
    lines += ["", "## Stage timings (s)", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in timings.items()]
    return "\n".join(lines)


def tile_rows(tiles: list[TileEntry]) -> list[JsonObject]:
    """The table of the tiles a sequence read: id, URL, sha256, point count and survey date (where the
    index gives them)."""
    return [{"id": t.id, "url": t.url, "sha256": t.sha256, "point_count": t.point_count,
             **({"survey_date": t.survey_date} if t.survey_date else {})} for t in tiles]


def registration_rows(regs: list[RegistrationRecord]) -> list[JsonObject]:
    """The per-submap registration table an operator reads."""
    return [{"submap": r.submap, "accepted": r.accepted, "reason": r.reason, "rmse_m": round(r.rmse_m, 4),
             "inlier_ratio": round(r.inlier_ratio, 3), "degenerate": r.degenerate,
             "weak": ",".join(r.weak_directions)} for r in regs]


def loop_rows(loops: list[LoopRecord]) -> list[JsonObject]:
    """The loop-closure table: pair, anchors, fit, verdict."""
    return [{"i": lp.i, "j": lp.j, "anchor_i": lp.anchor_i, "anchor_j": lp.anchor_j, "fitness": round(lp.fitness, 3),
             "rmse": round(lp.rmse, 4), "accepted": lp.accepted, "reason": lp.reason} for lp in loops]


def release_summary_rows(sequences: list[SequenceResult]) -> list[JsonObject]:
    """One row a sequence: counts, accuracy (when a reference was given) and build time."""
    rows = []
    for r in sequences:
        pkg, acc = r.package, r.accuracy or {}
        p, q = acc.get("position_error_m") or {}, acc.get("rotation_error_deg") or {}
        rows.append({"city": r.city, "sequence": r.sequence, "images": pkg.n_images,
                     "patches": pkg.n_patches, "pairs": pkg.n_pairs,
                     "pos_mean_m": _f(p.get("mean")), "pos_max_m": _f(p.get("max")),
                     "rot_mean_deg": _f(q.get("mean")), "rot_max_deg": _f(q.get("max")),
                     "build_s": _f(sum(r.timings.values()), ".1f")})
    return rows


def release_summary(version: str, release_dir: str | Path, sequences: list[SequenceResult],
                    manifest_sha256: str, verify: VerifyReport | None = None,
                    published: PublishReport | str | None = None) -> str:
    """Release-level summary: cities, sequences, images, accuracy, where it is, the manifest's checksum."""
    rows = release_summary_rows(sequences)
    cities = sorted({r["city"] for r in rows})
    lines = [f"# agloc release {version}", "",
             f"- cities: {', '.join(cities)} ({len(rows)} sequence(s))",
             f"- images: {sum(int(r['images'] or 0) for r in rows)}, ALS patches: "
             f"{sum(int(r['patches'] or 0) for r in rows)}",
             f"- release folder: `{release_dir}`",
             f"- MANIFEST.sha256 sha256: `{manifest_sha256}`"]
    if verify is not None:
        lines.append(f"- verification: {'ok' if verify.ok else 'FAILED'} ({verify.files} files, "
                     f"{verify.bytes} bytes)")
    if published:
        where = published if isinstance(published, str) else published.url
        lines.append(f"- published: {redact(str(where))}")
    cols = ["city", "sequence", "images", "patches", "pairs", "pos_mean_m", "pos_max_m", "rot_mean_deg",
            "rot_max_deg", "build_s"]
    lines += ["", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(lines)
