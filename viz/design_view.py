"""A layout under review: the ball's magnets and the socket's sensors in 3D, and the bound map.

``joint-calib viz RIG.toml`` (a rig file instead of a log or dataset): what ``joint-calib design``
wrote, or any rig a designer edits. The map is ``bound``'s Cramér–Rao map over the limits, drawn
as pictures a designer can read at a glance: one image per band of q2, q0 across and q1 up, each
cell coloured by the worst bound over the q2 values in its band, on one colour scale for all the
bands (a legend strip and the figures beside it in a text document). Cells outside the limits are
dark grey, badly observable cells (bound above ``bad_factor`` × median) are ringed in white.
"""

from __future__ import annotations

import math
import uuid
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from joint_calib.field import Geometry
from joint_calib.rig import Rig, load_rig
from joint_calib.train.bound import BAD_FACTOR, BoundMap, ReadingNoise, bound_map

from .geometry import geometry_from_rig, log_ball, log_socket
from .review import APPLICATION_ID, Review

BANDS = 4
"""Images of the map: the q2 range in this many bands."""

CELL_PX = 12
"""Pixels per grid cell, so a 4° grid of the shoulder's limits draws a few hundred pixels wide."""

OUTSIDE = np.array([40, 40, 45], dtype=np.uint8)

# viridis's ends and three stops between (van der Walt & Smith, matplotlib's default colour map):
# dark blue for a small bound, yellow for the worst, readable in grey and by colour-blind eyes
_STOPS = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=float
)


def colour(value: np.ndarray, top: float) -> np.ndarray:
    """``value`` (deg) on 0..``top`` as RGB ``(..., 3)`` uint8; above ``top`` is the top colour."""
    t = np.clip(np.asarray(value, dtype=float) / max(top, 1e-12), 0, 1)
    x = np.linspace(0, 1, len(_STOPS))
    rgb = np.stack([np.interp(t, x, _STOPS[:, c]) for c in range(3)], axis=-1)
    return rgb.astype(np.uint8)


def _cells(rig: Rig, bmap: BoundMap) -> tuple[np.ndarray, list[np.ndarray]]:
    """Grid indices ``(K, 3)`` of the map's poses and each axis' cell centres (rad)."""
    box = rig.limits.bounds()
    idx, centres = [], []
    for k, (lo, hi) in enumerate(box):
        n = max(1, int(math.ceil((hi - lo) / bmap.step_rad)))
        w = (hi - lo) / n
        idx.append(np.clip(np.floor((bmap.q[:, k] - lo) / w).astype(int), 0, n - 1))
        centres.append(lo + (np.arange(n) + 0.5) * w)
    return np.stack(idx, axis=1), centres


def band_images(
    rig: Rig, bmap: BoundMap, *, bands: int = BANDS, bad_factor: float = BAD_FACTOR
) -> tuple[list[tuple[np.ndarray, tuple[float, float]]], float]:
    """Per q2 band: an RGB image (q1 up, q0 across) and the band's q2 range (rad); and the
    colour scale's top (deg): the worst finite bound."""
    idx, centres = _cells(rig, bmap)
    deg = np.degrees(bmap.bound.rms_rad)
    finite = np.isfinite(deg)
    top = float(deg[finite].max()) if finite.any() else 1.0
    bad_at = bad_factor * float(np.median(deg[finite])) if finite.any() else math.inf
    n0, n1, n2 = (len(c) for c in centres)
    edges = np.linspace(0, n2, min(bands, n2) + 1).round().astype(int)
    out = []
    for b0, b1 in zip(edges[:-1], edges[1:], strict=True):
        sel = (idx[:, 2] >= b0) & (idx[:, 2] < b1)
        worst = np.full((n1, n0), np.nan)
        vals = np.where(finite[sel], deg[sel], 10 * top)  # not observable: beyond the scale
        np.fmax.at(worst, (idx[sel, 1], idx[sel, 0]), vals)
        img = np.where(np.isnan(worst)[..., None], OUTSIDE, colour(np.nan_to_num(worst), top))
        img = img[::-1]  # q1 up
        big = np.repeat(np.repeat(img, CELL_PX, axis=0), CELL_PX, axis=1)
        bad = (worst > bad_at)[::-1]
        for r, c in zip(*np.nonzero(bad), strict=True):  # ring a badly observable cell
            y, x = r * CELL_PX, c * CELL_PX
            big[y, x : x + CELL_PX] = big[y + CELL_PX - 1, x : x + CELL_PX] = 255
            big[y : y + CELL_PX, x] = big[y : y + CELL_PX, x + CELL_PX - 1] = 255
        q2 = centres[2]
        w = (q2[1] - q2[0]) if len(q2) > 1 else bmap.step_rad
        out.append((big, (float(q2[b0] - w / 2), float(q2[b1 - 1] + w / 2))))
    return out, top


def legend(top: float, width: int = 256, height: int = 24) -> np.ndarray:
    """The colour scale, 0° on the left to ``top`` on the right."""
    row = colour(np.linspace(0, top, width), top)
    return np.repeat(row[None], height, axis=0)


def design_document(rig: Rig, source: str, report: dict, bands: list, top: float) -> str:
    lines = [
        f"# Layout: {source}",
        "",
        f"{len(rig.sim.magnets) if rig.sim else 0} magnets, "
        f"{len(rig.sim.sensors) if rig.sim else 0} sensors.",
        "",
        "## Bound over the limits (`joint-calib bound`)",
        "",
        f"On a {report['grid_step_deg']:.3g}° grid ({report['poses']} poses): median "
        f"**{report['median_deg']:.4f}°**, p95 **{report['p95_deg']:.4f}°**, worst "
        f"**{report['max_deg']:.4f}°**; badly observable (> {report['bad_factor']:g} × median = "
        f"{report['bad_threshold_deg']:.4f}°): **{100 * report['bad_fraction']:.1f} %**.",
        "",
        "## How to read the map",
        "",
        "One image per band of q2; in each, q0 runs left to right and q1 bottom to top, one "
        "cell per grid step. A cell's colour is the worst bound over the q2 values of its band, "
        f"from dark blue (0°) to yellow ({top:.3f}°, the worst anywhere); the *legend* strip "
        "shows the scale. Dark grey: outside the limits. A white ring: badly observable.",
        "",
        "| image | q2 from (rad) | q2 to (rad) |",
        "|---|---|---|",
    ]
    for i, (_, (a, b)) in enumerate(bands):
        lines.append(f"| band {i} | {a:.2f} | {b:.2f} |")
    box = rig.limits.bounds()
    lines += [
        "",
        f"q0 across: {box[0][0]:.2f} to {box[0][1]:.2f} rad; "
        f"q1 up: {box[1][0]:.2f} to {box[1][1]:.2f} rad.",
    ]
    return "\n".join(lines) + "\n"


def build_design_review(
    path: str | Path, *, grid_deg: float = 4.0, recording_id: str | None = None
) -> Review:
    """The review of a rig file's layout: 3D ball and socket, the bound map's images."""
    path = Path(path)
    rig = load_rig(path)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or str(uuid.uuid4()))
    rec.send_recording_name(path.name)
    geometry = geometry_from_rig(rig, source=str(path))
    log_socket(rec, geometry)
    log_ball(rec, geometry, "/joint/ball", label="ball")
    geom = Geometry.from_rig(rig if rig.sim is not None else load_rig(None))
    noise = ReadingNoise.from_rig(rig, geom.sensor_count)
    bmap = bound_map(rig, geom, noise, math.radians(grid_deg))
    report = bmap.report()
    bands, top = band_images(rig, bmap)
    for i, (img, _) in enumerate(bands):
        rec.log(f"/bound/band{i}", rr.Image(img), static=True)
    rec.log("/bound/legend", rr.Image(legend(top)), static=True)
    doc = design_document(rig, str(path), report, bands, top)
    rec.log("/metadata/design", rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN), static=True)
    views = [
        rrb.Spatial2DView(
            origin=f"/bound/band{i}", name=f"bound, q2 {a:.2f}…{b:.2f} rad (q0 →, q1 ↑)"
        )
        for i, (_, (a, b)) in enumerate(bands)
    ]
    views.append(rrb.Spatial2DView(origin="/bound/legend", name=f"legend: 0 … {top:.3f}°"))
    blueprint = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="/joint", name="Layout: ball & socket"),
                rrb.TextDocumentView(origin="/metadata/design", name="Bound"),
                row_shares=[3, 2],
            ),
            rrb.Grid(*views),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )
    notes = [f"layout of {path} and its bound map ({report['poses']} poses, {len(bands)} q2 bands)"]
    return Review(rec, blueprint, "design", path, {}, notes, {})
