"""Top-down, north-up, ego-centred pictures of ``unrest/Town-v0`` (PIL), and GIF saving.

A frame shows the paved area (roads, junctions, sidewalks, zebra crossings), lane marks
(dashed between lanes of one direction, solid at the centre of the road), stop lines (white at
stop signs, in the light's colour at signals), the ego's route ahead, the other vehicles, the
pedestrians, the ego, a status line and an optional caption (``TownEnv.set_caption``). It
draws a ``perception.Perception`` (the ego, its route) and a ``perception.Scene`` (everything
else in the picture) on the town's static map.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from unrest.envs.town.geometry import box_corners, lane_quads
from unrest.envs.town.perception import Perception, Scene
from unrest.envs.town.world import Lane, load_map

Color = tuple[int, int, int]
ToPixel = Callable[[tuple[float, float]], tuple[float, float]]
GRASS: Color = (58, 74, 58)
ROAD: Color = (70, 70, 74)
SIDEWALK: Color = (150, 150, 145)
MARK: Color = (235, 235, 235)
CENTRE: Color = (225, 190, 60)
ROUTE: Color = (80, 150, 255)
VEHICLE: Color = (90, 120, 200)
EGO: Color = (230, 50, 50)
PEDESTRIAN: Color = (255, 160, 40)
LIGHT: dict[str, Color] = {"r": (230, 40, 40), "y": (240, 200, 40), "g": (60, 200, 80)}


def _offset(shape: Sequence[tuple[float, float]], d: float) -> list[tuple[float, float]]:
    """The polyline shifted ``d`` m to its left (per-vertex normals of adjacent segments)."""
    out = []
    n = len(shape)
    for i in range(n):
        a, b = shape[max(i - 1, 0)], shape[min(i + 1, n - 1)]
        dx, dy = b[0] - a[0], b[1] - a[1]
        norm = math.hypot(dx, dy) or 1.0
        out.append((shape[i][0] - dy / norm * d, shape[i][1] + dx / norm * d))
    return out


class TopDownRenderer:
    """Draws frames of one town; ``size`` px square at ``scale`` px/m around the ego."""

    def __init__(self, town: str, size: int = 400, scale: float = 4.0) -> None:
        self.town = town
        self.size, self.scale = size, scale
        self.reach = 0.5 * size / scale + 5.0  # m from the ego (along x and y) worth drawing
        self.map = load_map(town)
        lanes = list(self.map.lanes.values())
        self._lanes = lanes
        boxes = []
        for ln in lanes:
            xs = [p[0] for p in ln.shape] or [0.0]
            ys = [p[1] for p in ln.shape] or [0.0]
            boxes.append((min(xs), min(ys), max(xs), max(ys)))
        self._boxes = np.asarray(boxes)
        # Dashed marks between neighbouring lanes of one edge; solid centre line on the left
        # of each edge's leftmost drivable lane.
        self._dashes: list[list[tuple[float, float]]] = []
        self._centres: list[list[tuple[float, float]]] = []
        for _, _, drive in self.map.edges.values():
            ordered = sorted((self.map.lanes[k] for k in drive), key=lambda ln: ln.index)
            for lane in ordered[:-1]:
                self._dashes.append(_offset(lane.shape, 0.5 * lane.width))
            self._centres.append(_offset(ordered[-1].shape, 0.5 * ordered[-1].width))
        # Stop lines: (segment, light id, link index) at the end of every controlled lane.
        self._stops: list[tuple[list[tuple[float, float]], str, int]] = []
        for lane_id, conns in self.map.connections.items():
            lane = self.map.lanes[lane_id]
            controlled = [c for c in conns if c.tl or c.state in "sw"]
            if not controlled or len(lane.shape) < 2:
                continue
            left = _offset(lane.shape[-2:], 0.5 * lane.width)[-1]
            right = _offset(lane.shape[-2:], -0.5 * lane.width)[-1]
            c = controlled[0]
            self._stops.append(([left, right], c.tl, c.link_index))

    def frame(self, p: Perception, scene: Scene, progress: float, caption: str = "") -> np.ndarray:
        """An (size, size, 3) uint8 picture of ``p`` and ``scene`` (within ``reach`` of the
        ego), with ``progress`` (m, the farthest route arc length reached) in the status line
        and ``caption`` under it all."""
        st, trip = p.ego, p.trip
        cx, cy = st.x, st.y
        half = self.reach
        img = Image.new("RGB", (self.size, self.size), GRASS)
        draw = ImageDraw.Draw(img)
        s, mid = self.scale, 0.5 * self.size

        def px(q: tuple[float, float]) -> tuple[float, float]:
            return (mid + (q[0] - cx) * s, mid - (q[1] - cy) * s)

        b = self._boxes
        visible = np.nonzero(
            (b[:, 2] > cx - half)
            & (b[:, 0] < cx + half)
            & (b[:, 3] > cy - half)
            & (b[:, 1] < cy + half)
        )[0]
        for j in self.map.junctions.values():
            if abs(j.x - cx) < half + 30 and abs(j.y - cy) < half + 30 and len(j.shape) >= 3:
                draw.polygon([px(q) for q in j.shape], fill=ROAD)
        lanes = [self._lanes[i] for i in visible.tolist()]
        for kind, color in (
            ("sidewalk", SIDEWALK),
            ("walkingarea", SIDEWALK),
            ("drive", ROAD),
            ("internal", ROAD),
        ):
            for ln in lanes:
                if ln.kind == kind:
                    self._lane(draw, ln, color, px)
        for ln in lanes:
            if ln.kind == "crossing":
                self._zebra(draw, ln, px)
        for line in self._dashes:
            if any(abs(x - cx) < half and abs(y - cy) < half for x, y in line):
                self._dashed(draw, [px(q) for q in line])
        for line in self._centres:
            if any(abs(x - cx) < half and abs(y - cy) < half for x, y in line):
                draw.line([px(q) for q in line], fill=CENTRE, width=max(1, round(0.15 * s)))
        for seg, tl, index in self._stops:
            if not any(abs(x - cx) < half and abs(y - cy) < half for x, y in seg):
                continue
            color = LIGHT.get(scene.lights[tl][index].lower(), MARK) if tl else MARK
            draw.line([px(q) for q in seg], fill=color, width=max(2, round(0.5 * s)))

        route = trip.route
        pts = [px((route.xs[i], route.ys[i])) for i in range(p.index, len(route.xs), 2)]
        if len(pts) >= 2:
            draw.line(pts, fill=ROUTE, width=max(1, round(0.4 * s)))
        for a in scene.vehicles:
            draw.polygon([px(q) for q in box_corners(a.box)], fill=VEHICLE, outline=(20, 20, 30))
        for a in scene.pedestrians:
            u, v = px((a.x, a.y))
            r = max(2.0, 0.4 * s)
            draw.ellipse((u - r, v - r, u + r, v + r), fill=PEDESTRIAN)
        c = trip.ego
        corners = box_corners((st.x, st.y, st.yaw, c.length, c.width))
        draw.polygon([px(q) for q in corners], fill=EGO, outline=(255, 255, 255))

        status = (
            f"{trip.town.name} / {trip.weather.name}  t={p.time:5.1f}s  v={st.speed:4.1f} m/s  "
            f"route {100.0 * progress / max(1.0, route.length):3.0f}%"
        )
        draw.rectangle((0, 0, self.size, 14), fill=(0, 0, 0))
        draw.text((4, 2), status, fill=MARK)
        if caption:
            draw.rectangle((0, self.size - 16, self.size, self.size), fill=(0, 0, 0))
            draw.text((4, self.size - 14), caption, fill=MARK)
        return np.asarray(img)

    def _lane(self, draw: ImageDraw.ImageDraw, ln: Lane, color: Color, px: ToPixel) -> None:
        pts = [px(p) for p in ln.shape]
        if ln.kind == "walkingarea":
            if len(pts) >= 3:
                draw.polygon(pts, fill=color)
            return
        for quad in lane_quads(pts, 0.5 * ln.width * self.scale):
            draw.polygon(quad, fill=color)

    def _zebra(self, draw: ImageDraw.ImageDraw, ln: Lane, px: ToPixel) -> None:
        """Stripes along the crossing's axis every metre, as wide as the crossing."""
        if len(ln.shape) < 2:
            return
        (ax, ay), (bx, by) = ln.shape[0], ln.shape[-1]
        length = math.hypot(bx - ax, by - ay)
        width = max(1, round(ln.width * self.scale))
        for k in range(int(length)):
            if k % 2:
                continue
            t0, t1 = k / length, min(1.0, (k + 0.6) / length)
            p0 = (ax + t0 * (bx - ax), ay + t0 * (by - ay))
            p1 = (ax + t1 * (bx - ax), ay + t1 * (by - ay))
            draw.line([px(p0), px(p1)], fill=MARK, width=width)

    def _dashed(self, draw: ImageDraw.ImageDraw, pts: list[tuple[float, float]]) -> None:
        dash, gap = 3.0 * self.scale, 3.0 * self.scale
        width = max(1, round(0.15 * self.scale))
        for (ax, ay), (bx, by) in itertools.pairwise(pts):
            d = math.hypot(bx - ax, by - ay)
            t = 0.0
            while t < d:
                t1 = min(d, t + dash)
                draw.line(
                    [
                        (ax + (bx - ax) * t / d, ay + (by - ay) * t / d),
                        (ax + (bx - ax) * t1 / d, ay + (by - ay) * t1 / d),
                    ],
                    fill=MARK,
                    width=width,
                )
                t = t1 + gap


def save_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = 10.0) -> Path:
    """Write RGB frames as a looping GIF at ``fps`` frames per second."""
    if not frames:
        raise ValueError("no frames to save")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    images[0].save(
        path,
        save_all=True,
        append_images=images[1:],
        duration=round(1000.0 / fps),
        loop=0,
        optimize=False,
    )
    return path
