"""Static town geometry read from a SUMO network file, and ego routes planned on it.

The map is parsed once per process and town (``load_map``) with the standard library, so the
renderer and the tests can use it without a running simulation. Coordinates are SUMO's network
coordinates (x east, y north, metres).
"""

from __future__ import annotations

import functools
import gzip
import itertools
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from unrest.envs.town.config import NETS_DIR, RouteConfig

Point = tuple[float, float]

# Connection states (SUMO net format): which rule governs a link at its junction.
STOP_STATES = frozenset("sw")  # 's' minor road of a priority_stop junction, 'w' all-way stop
YIELD_STATES = frozenset("m")  # minor link of a priority junction: give way


@dataclass(frozen=True)
class Lane:
    id: str
    edge: str
    index: int
    shape: tuple[Point, ...]
    width: float  # m
    speed: float  # m/s, speed limit
    length: float  # m
    kind: str  # "drive", "sidewalk", "internal", "crossing" or "walkingarea"


@dataclass(frozen=True)
class Connection:
    """A link from the end of one lane into the next, through junction-internal lanes."""

    from_lane: str
    to_lane: str
    via: tuple[str, ...]  # internal lanes in driving order
    direction: str  # SUMO dir: s, l, r, t (turnaround), L, R
    state: str  # SUMO link state: M, m, s, w, o (signal), =...
    tl: str  # traffic light id, "" when unsignalised
    link_index: int  # index into the light's state string, -1 when unsignalised


@dataclass(frozen=True)
class Junction:
    id: str
    type: str  # SUMO junction type: traffic_light, allway_stop, priority_stop, priority, ...
    x: float
    y: float
    shape: tuple[Point, ...]
    arms: int  # number of distinct neighbouring junctions


@dataclass(frozen=True)
class TownMap:
    name: str
    path: str
    lanes: dict[str, Lane]
    edges: dict[str, tuple[str, str, tuple[str, ...]]]  # id -> (from, to, drivable lane ids)
    connections: dict[str, tuple[Connection, ...]]  # from normal lane -> links
    junctions: dict[str, Junction]
    boundary: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax

    def successors(self, edge: str) -> tuple[str, ...]:
        """Edges reachable from ``edge`` by a drivable link other than a U-turn."""
        out: list[str] = []
        for lane in self.edges[edge][2]:
            for c in self.connections.get(lane, ()):
                to_edge = self.lanes[c.to_lane].edge
                if c.direction != "t" and to_edge not in out:
                    out.append(to_edge)
        return tuple(out)


def _shape(text: str) -> tuple[Point, ...]:
    pts = []
    for pair in text.split():
        x, y = pair.split(",")[:2]
        pts.append((float(x), float(y)))
    return tuple(pts)


def net_path(town: str) -> str:
    path = NETS_DIR / f"{town}.net.xml.gz"
    if not path.exists():
        raise FileNotFoundError(f"no network for town {town!r} at {path}")
    return str(path)


@functools.cache
def load_map(town: str) -> TownMap:
    path = net_path(town)
    with gzip.open(path) as f:
        root = ET.parse(f).getroot()
    lanes: dict[str, Lane] = {}
    edges: dict[str, tuple[str, str, tuple[str, ...]]] = {}
    for e in root.iter("edge"):
        eid = e.get("id", "")
        function = e.get("function", "normal")
        drive: list[str] = []
        for ln in e.iter("lane"):
            allow = ln.get("allow", "")
            if function == "normal":
                kind = "sidewalk" if allow == "pedestrian" else "drive"
            else:
                kind = function
            lane = Lane(
                id=ln.get("id", ""),
                edge=eid,
                index=int(ln.get("index", "0")),
                shape=_shape(ln.get("shape", "")),
                width=float(ln.get("width", "3.2")),
                speed=float(ln.get("speed", "13.89")),
                length=float(ln.get("length", "0")),
                kind=kind,
            )
            lanes[lane.id] = lane
            if kind == "drive":
                drive.append(lane.id)
        if function == "normal" and drive:
            edges[eid] = (e.get("from", ""), e.get("to", ""), tuple(drive))

    # Internal continuation: an internal lane may lead to a further internal lane.
    raw: list[ET.Element] = list(root.iter("connection"))
    internal_next: dict[str, str] = {}
    for c in raw:
        src = f"{c.get('from')}_{c.get('fromLane')}"
        if src.startswith(":") and c.get("via"):
            internal_next[src] = c.get("via", "")
    connections: dict[str, list[Connection]] = {}
    for c in raw:
        src = f"{c.get('from')}_{c.get('fromLane')}"
        dst = f"{c.get('to')}_{c.get('toLane')}"
        if src.startswith(":") or src not in lanes or dst not in lanes:
            continue
        if lanes[src].kind != "drive" or lanes[dst].kind != "drive":
            continue
        via: list[str] = []
        v = c.get("via", "")
        while v and v not in via:
            via.append(v)
            v = internal_next.get(v, "")
        connections.setdefault(src, []).append(
            Connection(
                from_lane=src,
                to_lane=dst,
                via=tuple(via),
                direction=c.get("dir", "s"),
                state=c.get("state", "M"),
                tl=c.get("tl", ""),
                link_index=int(c.get("linkIndex", "-1")) if c.get("tl") else -1,
            )
        )

    neighbours: dict[str, set[str]] = {}
    for a, b, _ in edges.values():
        neighbours.setdefault(a, set()).add(b)
        neighbours.setdefault(b, set()).add(a)
    junctions = {
        j.get("id", ""): Junction(
            id=j.get("id", ""),
            type=j.get("type", ""),
            x=float(j.get("x", "0")),
            y=float(j.get("y", "0")),
            shape=_shape(j.get("shape", "")),
            arms=len(neighbours.get(j.get("id", ""), ())),
        )
        for j in root.iter("junction")
        if j.get("type") != "internal"
    }
    loc = root.find("location")
    bounds = tuple(
        float(v)
        for v in (loc.get("convBoundary", "0,0,0,0") if loc is not None else "0,0,0,0").split(",")
    )
    return TownMap(
        name=town,
        path=path,
        lanes=lanes,
        edges=edges,
        connections={k: tuple(v) for k, v in connections.items()},
        junctions=junctions,
        boundary=(bounds[0], bounds[1], bounds[2], bounds[3]),
    )


def lane_point(lane: Lane, pos: float) -> Point:
    """The point ``pos`` m along ``lane``'s shape (its end beyond its length)."""
    shape = lane.shape
    left = pos
    for a, b in itertools.pairwise(shape):
        d = math.dist(a, b)
        if left <= d or b == shape[-1]:
            t = min(1.0, left / d) if d > 0 else 0.0
            return (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]))
        left -= d
    return shape[-1]


@functools.cache
def town_sidewalks(town: str) -> tuple[Lane, ...]:
    """Sidewalk lanes of a town, in id order (where pedestrians start and end)."""
    town_map = load_map(town)
    return tuple(
        town_map.lanes[k] for k in sorted(town_map.lanes) if town_map.lanes[k].kind == "sidewalk"
    )


@dataclass(frozen=True)
class StopLine:
    """Where the route enters a junction, and the rule that governs the ego's link there."""

    s: float  # m of route arc length at the stop line
    junction: str
    control: str  # "light", "stop", "yield" or "major"
    tl: str
    link_index: int
    x: float
    y: float
    s_exit: float  # m of route arc length where the route leaves the junction


@dataclass(frozen=True)
class Route:
    """The ego's route: lanes in order and their centreline resampled every ``SPACING`` m.

    ``xs, ys, headings, limits`` are plain lists (fast scalar indexing in the step loop);
    point i lies at arc length ``i * SPACING``.
    """

    edges: tuple[str, ...]
    lanes: tuple[str, ...]  # normal and internal lanes in driving order
    xs: list[float]
    ys: list[float]
    headings: list[float]  # rad
    limits: list[float]  # m/s, speed limit of the lane under each point
    length: float  # m, arc length of the last point
    stops: tuple[StopLine, ...]


SPACING = 1.0  # m between resampled route points


def _resample(
    pieces: list[tuple[tuple[Point, ...], float]],
) -> tuple[list[float], list[float], list[float]]:
    """Concatenate polylines (each with a speed limit) and resample them every SPACING m."""
    pts: list[Point] = []
    lim: list[float] = []
    for shape, limit in pieces:
        for p in shape:
            if not pts or math.dist(pts[-1], p) > 1e-6:
                pts.append(p)
                lim.append(limit)
    arr = np.asarray(pts)
    seg = np.hypot(*np.diff(arr, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, cum[-1], SPACING)
    xs = np.interp(s, cum, arr[:, 0])
    ys = np.interp(s, cum, arr[:, 1])
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(lim) - 1)
    limits = np.asarray(lim)[idx]
    return xs.tolist(), ys.tolist(), limits.tolist()


def _choose_lanes(
    town: TownMap, edges: list[str], rng: np.random.Generator | None
) -> list[str] | None:
    """One drivable lane per edge such that each connects straight into the next (no lane
    changes on the route), or None. A backward pass keeps the lanes that can still reach the
    end; the first lane is drawn with ``rng`` (the rightmost one without)."""
    feasible: list[set[str]] = [set(town.edges[edges[-1]][2])]
    for e in reversed(edges[:-1]):
        ok = {
            lane
            for lane in town.edges[e][2]
            if any(c.to_lane in feasible[0] for c in town.connections.get(lane, ()))
        }
        if not ok:
            return None
        feasible.insert(0, ok)
    first = sorted(feasible[0])
    chosen = [first[int(rng.integers(len(first)))] if rng is not None else first[0]]
    for i in range(1, len(edges)):
        options = sorted(
            c.to_lane
            for c in town.connections.get(chosen[-1], ())
            if c.to_lane in feasible[i] and town.lanes[c.to_lane].edge == edges[i]
        )
        chosen.append(options[0])
    return chosen


def build_route(town: TownMap, edges: list[str], lanes: list[str], cfg: RouteConfig) -> Route:
    pieces: list[tuple[tuple[Point, ...], float]] = []
    all_lanes: list[str] = []
    marks: list[tuple[int, Connection]] = []  # (piece index where the junction starts, link)
    for i, lane_id in enumerate(lanes):
        lane = town.lanes[lane_id]
        pieces.append((lane.shape, lane.speed))
        all_lanes.append(lane_id)
        if i + 1 < len(lanes):
            conn = next(c for c in town.connections[lane_id] if c.to_lane == lanes[i + 1])
            marks.append((len(pieces), conn))
            for v in conn.via:
                pieces.append((town.lanes[v].shape, town.lanes[v].speed))
                all_lanes.append(v)
    # Arc length at the start of every piece, to place stop lines.
    starts = [0.0]
    for shape, _ in pieces:
        starts.append(starts[-1] + sum(math.dist(a, b) for a, b in itertools.pairwise(shape)))
    # The joins between pieces are (nearly) coincident points, so piece lengths add up.
    xs, ys, limits = _resample(pieces)
    n_via = {id(c): len(c.via) for _, c in marks}
    stops: list[StopLine] = []
    for piece, conn in marks:
        s = starts[piece]
        s_exit = starts[piece + n_via[id(conn)]]
        j = town.edges[town.lanes[conn.from_lane].edge][1]
        if conn.tl:
            control = "light"
        elif conn.state in STOP_STATES:
            control = "stop"
        elif conn.state in YIELD_STATES:
            control = "yield"
        else:
            control = "major"
        i = min(int(s / SPACING), len(xs) - 1)
        stops.append(StopLine(s, j, control, conn.tl, conn.link_index, xs[i], ys[i], s_exit))
    # Trim the start and the destination margins.
    first = int(cfg.start_offset / SPACING)
    last = len(xs) - int(cfg.end_margin / SPACING)
    xs, ys, limits = xs[:last], ys[:last], limits[:last]
    headings = [
        math.atan2(
            ys[min(i + 1, len(xs) - 1)] - ys[max(i - 1, 0)],
            xs[min(i + 1, len(xs) - 1)] - xs[max(i - 1, 0)],
        )
        for i in range(len(xs))
    ]
    shift = first * SPACING
    xs, ys, headings, limits = xs[first:], ys[first:], headings[first:], limits[first:]
    stops = [
        StopLine(
            st.s - shift,
            st.junction,
            st.control,
            st.tl,
            st.link_index,
            st.x,
            st.y,
            st.s_exit - shift,
        )
        for st in stops
        if st.s - shift > 0.0 and st.s - shift < (len(xs) - 1) * SPACING
    ]
    return Route(
        edges=tuple(edges),
        lanes=tuple(all_lanes),
        xs=xs,
        ys=ys,
        headings=headings,
        limits=limits,
        length=(len(xs) - 1) * SPACING,
        stops=tuple(stops),
    )


def random_edge_walk(
    town: TownMap,
    rng: np.random.Generator,
    min_length: float,
    max_length: float,
    min_junctions: int = 0,
    start: str | None = None,
    tries: int = 200,
) -> list[str]:
    """A random walk over edges without U-turns or repeated edges, between the bounds.

    Length counts drivable lane lengths (junction interiors excluded); junctions count those
    with three or more arms that the walk passes through."""
    edge_ids = sorted(town.edges)
    for _ in range(tries):
        first = start if start is not None else edge_ids[int(rng.integers(len(edge_ids)))]
        walk = [first]
        length = town.lanes[town.edges[first][2][0]].length
        junctions = 0
        target = float(rng.uniform(min_length, max_length))
        while length < target:
            options = [e for e in town.successors(walk[-1]) if e not in walk]
            if not options:
                break
            nxt = options[int(rng.integers(len(options)))]
            if town.junctions[town.edges[walk[-1]][1]].arms >= 3:
                junctions += 1
            walk.append(nxt)
            length += town.lanes[town.edges[nxt][2][0]].length
        if min_length <= length <= max_length + 200.0 and junctions >= min_junctions:
            return walk
    raise RuntimeError(f"no route of {min_length}-{max_length} m in town {town.name}")


MIN_NEAR_EDGES = 8  # a walk near a point starts on one of at least this many nearest edges


@functools.cache
def _edge_segments(town: str) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The town's edge ids (sorted) and the segments of their first lanes: the edge index of
    each segment ``[S]``, its end points ``[S, 2]`` and ``[S, 2]`` and the lane position of
    its start ``[S]`` (m)."""
    town_map = load_map(town)
    ids = sorted(town_map.edges)
    index, starts, ends, offsets = [], [], [], []
    for k, e in enumerate(ids):
        shape = town_map.lanes[town_map.edges[e][2][0]].shape
        along = 0.0
        for p, q in itertools.pairwise(shape):
            index.append(k)
            starts.append(p)
            ends.append(q)
            offsets.append(along)
            along += math.dist(p, q)
    arrays = (np.asarray(starts, dtype=float), np.asarray(ends, dtype=float), np.asarray(offsets))
    return ids, np.asarray(index), *arrays


def walk_near(
    town: TownMap,
    rng: np.random.Generator,
    point: tuple[float, float],
    radius: float,
    min_length: float,
    max_length: float,
) -> tuple[list[str], tuple[float, float]]:
    """A ``random_edge_walk`` from an edge that passes within ``radius`` m of ``point`` (or
    from one of the ``MIN_NEAR_EDGES`` nearest, where fewer do), and the span of lane
    positions of its first lane within ``radius`` of ``point`` (about: that of its nearest
    segment); ([], ...) when five walks from it fall short of ``min_length``."""
    ids, index, a, b, offsets = _edge_segments(town.name)
    ab = b - a  # [S, 2]
    t = np.clip(((point - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-9), 0.0, 1.0)
    seg = np.hypot(*(a + t[:, None] * ab - point).T)  # [S] m from the point
    dist = np.full(len(ids), np.inf)
    np.minimum.at(dist, index, seg)  # [E] m, nearest point of each edge's first lane
    order = np.argsort(dist, kind="stable")
    pool = order[: max(MIN_NEAR_EDGES, int((dist < radius).sum()))]
    k = int(pool[int(rng.integers(len(pool)))])
    s = int(np.flatnonzero(index == k)[np.argmin(seg[index == k])])  # its nearest segment
    nearest = float(offsets[s] + t[s] * math.hypot(*ab[s]))  # m, lane position nearest
    half = math.sqrt(max(radius * radius - float(seg[s]) ** 2, 0.0))
    span = (max(0.0, nearest - half), nearest + half)
    try:
        return random_edge_walk(town, rng, min_length, max_length, start=ids[k], tries=5), span
    except RuntimeError:
        return [], span


def plan_route(town: TownMap, rng: np.random.Generator, cfg: RouteConfig) -> Route:
    """A random ego route with the lengths and junction count of ``cfg``."""
    for _ in range(100):
        edges = random_edge_walk(town, rng, cfg.min_length, cfg.max_length, cfg.min_junctions)
        lanes = _choose_lanes(town, edges, rng)
        if lanes is not None:
            return build_route(town, edges, lanes, cfg)
    raise RuntimeError(f"no lane-consistent route in town {town.name}")


def route_from_edges(town: TownMap, edges: list[str], cfg: RouteConfig) -> Route:
    """A route along given edges (tests and scripted scenarios); lanes as rightmost as fit."""
    lanes = _choose_lanes(town, edges, None)
    if lanes is None:
        raise ValueError(f"edges {edges} are not connected lane by lane")
    return build_route(town, edges, lanes, cfg)
