"""Plane geometry for the step loop: oriented boxes and the paved-area raster.

Scalar functions use ``math`` on floats: for a handful of boxes per step this is several
times faster than numpy's per-call overhead.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Iterator, Sequence

import numpy as np
from PIL import Image, ImageDraw

from unrest.envs.town.world import load_map

Box = tuple[float, float, float, float, float]  # centre x, centre y, yaw (rad), length, width


def wrap_angle(a: float) -> float:
    """``a`` wrapped into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def box_corners(box: Box) -> list[tuple[float, float]]:
    x, y, yaw, length, width = box
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    return [
        (x + c * dx - s * dy, y + s * dx + c * dy)
        for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
    ]


def boxes_overlap(a: Box, b: Box) -> bool:
    """Separating-axis test of two oriented rectangles."""
    ca, cb = box_corners(a), box_corners(b)
    for yaw in (a[2], a[2] + 0.5 * math.pi, b[2], b[2] + 0.5 * math.pi):
        ux, uy = math.cos(yaw), math.sin(yaw)
        pa = [px * ux + py * uy for px, py in ca]
        pb = [px * ux + py * uy for px, py in cb]
        if max(pa) < min(pb) or max(pb) < min(pa):
            return False
    return True


def lane_quads(pts: Sequence[tuple[float, float]], r: float) -> Iterator[list[tuple[float, float]]]:
    """The rectangle around each segment of the polyline ``pts``, ``r`` to either side of it
    (a zero-length segment has none): a lane's paved area, segment by segment. Filled quads,
    not PIL's wide lines, which leave aliasing gaps between abutting diagonal lanes."""
    for (ax, ay), (bx, by) in itertools.pairwise(pts):
        d = math.hypot(bx - ax, by - ay)
        if d == 0.0:
            continue
        nx, ny = -(by - ay) / d * r, (bx - ax) / d * r
        yield [(ax + nx, ay + ny), (bx + nx, by + ny), (bx - nx, by - ny), (ax - nx, ay - ny)]


RASTER_RESOLUTION = 0.5  # m per cell of the paved-area raster


@functools.cache
def paved_raster(town: str) -> tuple[np.ndarray, float, float]:
    """Boolean raster of the paved area (roads, junctions, sidewalks, crossings) of a town,
    row 0 at ``ymin``, with its origin (xmin, ymin). Everything else holds the static world:
    kerbs, buildings, poles, so a box corner outside the paved area is a static collision."""
    town_map = load_map(town)
    xmin, ymin, xmax, ymax = town_map.boundary
    margin = 20.0
    x0, y0 = xmin - margin, ymin - margin
    w = int((xmax - xmin + 2 * margin) / RASTER_RESOLUTION) + 1
    h = int((ymax - ymin + 2 * margin) / RASTER_RESOLUTION) + 1
    img = Image.new("1", (w, h), 0)
    draw = ImageDraw.Draw(img)

    def px(p: tuple[float, float]) -> tuple[float, float]:
        return ((p[0] - x0) / RASTER_RESOLUTION, (p[1] - y0) / RASTER_RESOLUTION)

    for j in town_map.junctions.values():
        if len(j.shape) >= 3:
            draw.polygon([px(p) for p in j.shape], fill=1)
    for lane in town_map.lanes.values():
        pts = [px(p) for p in lane.shape]
        if lane.kind == "walkingarea" and len(pts) >= 3:
            draw.polygon(pts, fill=1)
        elif len(pts) >= 2:
            # A quarter metre wider than the lane on each side, and discs at the joints.
            r = (0.5 * lane.width + 0.25) / RASTER_RESOLUTION
            for quad in lane_quads(pts, r):
                draw.polygon(quad, fill=1)
            for cx, cy in pts:
                draw.ellipse((cx - r, cy - r, cx + r, cy + r), fill=1)
    return np.asarray(img, dtype=bool), x0, y0


def off_paved(raster: tuple[np.ndarray, float, float], points: list[tuple[float, float]]) -> bool:
    """Whether any of ``points`` lies outside the paved area (or outside the raster)."""
    grid, x0, y0 = raster
    h, w = grid.shape
    for x, y in points:
        col = int((x - x0) / RASTER_RESOLUTION)
        row = int((y - y0) / RASTER_RESOLUTION)
        if not (0 <= row < h and 0 <= col < w) or not grid[row, col]:
            return True
    return False
