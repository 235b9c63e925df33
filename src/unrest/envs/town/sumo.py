"""SUMO under ``unrest/Town-v0``: the simulation's lifetime, the background traffic, the ego in it.

Every step the env's ego (a kinematic bicycle, ``dynamics.Bicycle``) is placed into SUMO with
``moveToXY`` so that the simulated traffic reacts to it, then SUMO advances 0.1 s. The traffic:
per-episode driver types hidden from the ego (``config.TrafficConfig``), vehicles and walkers
spawned away from the ego and topped up every second, drivers who notice the ego at
junctions only within their visibility range and, in the "stochastic" town, the misbehaviour
of ``hazards.py`` injected at the same 1 s cadence.

libsumo holds one simulation per process: only one ``Simulation`` may be open per process (a
second one raises at start); parallel environments are processes. SUMO's conventions (angles
in degrees clockwise from north, vehicle positions at the front bumper) end here: what this
module returns is in the env's frame (``config``'s units).
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile

import libsumo
import numpy as np
import sumo

from unrest.envs.town.config import DT, EgoConfig, TrafficConfig, Weather
from unrest.envs.town.dynamics import EgoState
from unrest.envs.town.hazards import RECKLESS_WALKER, Hazards, driver_type_attributes, walker_type
from unrest.envs.town.perception import (
    CONTEXT_RANGE,
    PEDESTRIAN_SIZE,
    Agent,
    Perception,
    Scene,
)
from unrest.envs.town.snapshot import Snapshot
from unrest.envs.town.world import (
    Route,
    StopLine,
    TownMap,
    lane_point,
    net_path,
    random_edge_walk,
    town_sidewalks,
    walk_near,
)

_C = libsumo.constants
_POSITION, _SPEED, _ANGLE = _C.VAR_POSITION, _C.VAR_SPEED, _C.VAR_ANGLE
_LENGTH, _WIDTH = _C.VAR_LENGTH, _C.VAR_WIDTH
_VARS = [_POSITION, _SPEED, _ANGLE, _LENGTH, _WIDTH]
_PERSON_VARS = [_POSITION, _SPEED, _ANGLE]
EGO = "ego"
TOP_UP_STEPS = 10  # steps (1 s) between top-ups of the traffic to its counts

# The open simulation of this process (libsumo holds one), or None.
_ACTIVE: Simulation | None = None


def lerp(bounds: tuple[float, float], t: float) -> float:
    """The point ``t`` (clipped to [0, 1]) of the way from ``bounds[0]`` to ``bounds[1]``."""
    return bounds[0] + (bounds[1] - bounds[0]) * min(1.0, max(0.0, t))


def _vehicle(
    vid: str, x: float, y: float, angle: float, speed: float, length: float, width: float
) -> Agent:
    """A SUMO vehicle at front bumper (x, y), heading ``angle`` (SUMO's degrees clockwise
    from north), as an agent: our boxes are centred, our yaw counter-clockwise from east."""
    yaw = math.radians(90.0 - angle)
    x -= 0.5 * length * math.cos(yaw)
    y -= 0.5 * length * math.sin(yaw)
    return Agent(vid, x, y, yaw, speed, length, width)


def _pedestrian(pid: str, x: float, y: float, angle: float, speed: float) -> Agent:
    """A SUMO person at (x, y), heading ``angle`` (as for ``_vehicle``), as an agent."""
    return Agent(pid, x, y, math.radians(90.0 - angle), speed, PEDESTRIAN_SIZE, PEDESTRIAN_SIZE)


def light_state(stop: StopLine) -> str:
    """The SUMO state char of the route's link at a light's stop line."""
    return libsumo.trafficlight.getRedYellowGreenState(stop.tl)[stop.link_index]


class Simulation:
    """This process's SUMO simulation of a town and its traffic, with the ego in it.

    ``start`` opens (or reloads) it for an episode, ``add_ego`` puts the ego and the traffic
    in, ``step`` moves the ego and advances; ``close`` ends it.
    """

    def __init__(self, ego: EgoConfig, traffic: TrafficConfig) -> None:
        self.ego_cfg, self.traffic = ego, traffic
        self._tmpdir = tempfile.mkdtemp(prefix="unrest-town-")
        self._running = False
        self._move_pending = False  # a moveToXY was sent and no step has executed it yet
        self.taken_over = False  # another Simulation of this process took libsumo over
        # Episode state, set by start().
        self.map: TownMap | None = None
        self.rng = np.random.default_rng(0)  # the env's generator: spawns draw from it
        self.driver_visibility: list[float] = []  # m, per driver type (hidden from the ego)
        self.driver_aggressiveness: list[float] = []  # in [0, 1], per driver type (hidden)
        self.vehicle_type: dict[str, int] = {}  # vehicle id -> its driver type
        self.vehicle_aggressiveness: dict[str, float] = {}  # vehicle id -> its driver's a
        self.hazards: Hazards | None = None  # the injected misbehaviour ("stochastic" only)
        self._ignoring: dict[str, bool] = {}  # vehicle id -> whether it ignores the ego now
        self._spawned = 0
        self._persons = 0
        self._traffic_on = True
        self._steps = 0  # since add_ego, for the top-up cadence
        self._snapshot: tuple[str, Snapshot] | None = None  # the loaded town's, by _load

    @property
    def running(self) -> bool:
        """Whether this simulation is open."""
        return self._running

    # ----------------------------------------------------------------------- lifetime

    def _sumo_args(self, town: str, seed: int, types_file: str) -> list[str]:
        return [
            "-n", net_path(town),
            "-a", types_file,
            "--step-length", str(DT),
            "--seed", str(seed),
            "--no-step-log", "--no-warnings",
            "--collision.action", "none",  # the ego's collisions are ours; SUMO's cars do not crash
            "--time-to-teleport", "60",  # resolves rare gridlocks of background traffic
            "--pedestrian.model", "striping",
            "--default.speeddev", "0",  # speed factors are drawn per driver type below
            "--save-state.rng",  # the snapshot of the loaded town records its generators
        ]  # fmt: skip

    def _driver_types(self, weather: Weather) -> list[str]:
        """Per-episode driver types (hidden from the ego), one per vehicle slot, as vType
        elements: aggressiveness a ~ U(0,1) drives the attributes, with independent jitter so
        types are not 1-D."""
        tc, w, rng = self.traffic, weather, self.rng
        n = max(1, 2 * tc.vehicles)
        lines = []
        self.driver_visibility, self.driver_aggressiveness = [], []
        for k in range(n):
            a = float(rng.uniform())
            j = rng.uniform(-0.15, 0.15, 5)
            speed_factor = lerp(tc.speed_factor, a + j[0])
            visibility = lerp(tc.visibility, 1.0 - a + j[1]) * w.visibility_scale
            tau = lerp(tc.tau, 1.0 - a + j[2])
            min_gap = lerp(tc.min_gap, 1.0 - a + j[3])
            ignore = lerp(tc.ignore_foe_prob, a * a + j[4])
            sigma = min(1.0, lerp(tc.sigma, float(rng.uniform())) + w.imperfection)
            extra = "" if tc.hazards is None else driver_type_attributes(tc.hazards, rng)
            self.driver_visibility.append(visibility)
            self.driver_aggressiveness.append(a)
            lines.append(
                f'<vType id="d{k}" speedFactor="{speed_factor:.3f}" tau="{tau:.3f}" '
                f'minGap="{min_gap:.3f}" sigma="{sigma:.3f}" impatience="{a:.3f}" '
                f'decel="{tc.decel * w.friction:.3f}" '
                f'emergencyDecel="{tc.emergency_decel * w.friction:.3f}" '
                f'jmIgnoreFoeProb="{ignore:.3f}" jmIgnoreFoeSpeed="8.0"{extra}/>'
            )
        if tc.hazards is not None:
            lines.append(walker_type())
        c = self.ego_cfg
        lines.append(
            f'<vType id="ego_t" length="{c.length}" width="{c.width}" minGap="0.5" '
            f'decel="{c.max_decel * w.friction:.2f}" color="1,0,0"/>'
        )
        return lines

    def start(
        self,
        town: TownMap,
        weather: Weather,
        seed: int,
        rng: np.random.Generator,
        hazard_rng: np.random.Generator | None = None,
    ) -> None:
        """Open SUMO on ``town`` (load it into the open simulation, or restart the loaded
        one from its snapshot) with SUMO's ``seed`` and driver types drawn from ``rng``,
        which the traffic spawns draw from too; the injected misbehaviour
        (``traffic.hazards``) draws from ``hazard_rng``."""
        if _ACTIVE is not None and _ACTIVE is not self:
            # libsumo runs one simulation per process: the env that starts last takes it
            # over, and the other is closed until its next reset (gymnasium's check_env
            # resets a second env beside the first to check its render modes).
            other = _ACTIVE
            other.close()
            other.taken_over = True
        self.taken_over = False
        self.map, self.rng = town, rng
        types = self._driver_types(weather)
        if self._snapshot is not None and self._snapshot[0] == town.name:
            # The town is loaded already: restart it from its snapshot (see snapshot.py).
            if self._move_pending:  # see close()
                self._move_pending = False
                libsumo.simulation.step()
            path = os.path.join(self._tmpdir, "episode.xml")
            self._snapshot[1].restart(path, seed, types, EGO)
        else:
            self._load(town.name, seed, types)
        self.vehicle_type, self._ignoring, self.vehicle_aggressiveness = {}, {}, {}
        self._spawned, self._persons = 0, 0
        h = self.traffic.hazards
        self.hazards = None
        if h is not None:
            assert hazard_rng is not None, "the stochastic town draws its hazards from a stream"
            self.hazards = Hazards(h, hazard_rng, weather.friction, TOP_UP_STEPS * DT)

    def _load(self, town: str, seed: int, types: list[str]) -> None:
        """(Re)load the network of ``town`` with SUMO's ``seed`` and the driver types
        ``types``, and snapshot it for the next episodes in this town."""
        global _ACTIVE
        os.environ.setdefault("SUMO_HOME", sumo.SUMO_HOME)
        os.makedirs(self._tmpdir, exist_ok=True)  # close() removes it; a start may follow
        types_file = os.path.join(self._tmpdir, "types.add.xml")
        with open(types_file, "w") as f:
            f.write("\n".join(["<additional>", *types, "</additional>"]))
        args = self._sumo_args(town, seed, types_file)
        if self._running:
            libsumo.load(args)
        else:
            libsumo.start(["sumo", *args])
            self._running = True
            _ACTIVE = self
        base = os.path.join(self._tmpdir, "loaded.xml")
        libsumo.simulation.saveState(base)
        self._snapshot = (town, Snapshot(base))

    def close(self) -> None:
        global _ACTIVE
        self._snapshot = None
        if self._running:
            self._running = False
            if _ACTIVE is self:
                _ACTIVE = None
            if self._move_pending:
                # A moveToXY that no step has executed outlives libsumo.close() and crashes the
                # process's next simulation (libsumo 1.28): execute it first.
                self._move_pending = False
                with contextlib.suppress(libsumo.TraCIException):
                    libsumo.simulationStep()
            libsumo.close()
        shutil.rmtree(self._tmpdir, ignore_errors=True)

    # ------------------------------------------------------------------------------ ego

    def add_ego(
        self, route: Route, depart_pos: float, ego: EgoState, traffic: bool
    ) -> tuple[list[Agent], list[Agent]]:
        """Insert the ego ``depart_pos`` m into its route's first lane and, with ``traffic``,
        the background vehicles and pedestrians away from it; then hand the ego over to its
        bicycle state ``ego``. Returns the agents around it (see ``step``)."""
        assert self.map is not None
        first_lane = self.map.lanes[route.lanes[0]]
        libsumo.route.add("r_ego", list(route.edges))
        libsumo.vehicle.add(
            EGO,
            "r_ego",
            typeID="ego_t",
            depart="now",
            departLane=str(first_lane.index),
            departPos=f"{depart_pos:.2f}",
            departSpeed="0",
        )
        start = (route.xs[0], route.ys[0])
        if traffic:
            for _ in range(self.traffic.vehicles):
                self.spawn_vehicle(start)
            for _ in range(self.traffic.pedestrians):
                self._spawn_pedestrian(start)
        libsumo.simulationStep()
        libsumo.vehicle.setSpeedMode(EGO, 0)
        libsumo.vehicle.setLaneChangeMode(EGO, 0)
        libsumo.vehicle.subscribeContext(EGO, _C.CMD_GET_VEHICLE_VARIABLE, CONTEXT_RANGE, _VARS)
        libsumo.vehicle.subscribeContext(
            EGO, _C.CMD_GET_PERSON_VARIABLE, CONTEXT_RANGE, _PERSON_VARS
        )
        self._traffic_on = traffic
        self._steps = 0
        self._place_ego(ego)
        libsumo.simulationStep()
        self._move_pending = False
        return self._around(ego)

    def _place_ego(self, st: EgoState) -> None:
        half = 0.5 * self.ego_cfg.length
        fx, fy = st.x + half * math.cos(st.yaw), st.y + half * math.sin(st.yaw)
        angle = (90.0 - math.degrees(st.yaw)) % 360.0
        # keepRoute=2: mapped onto whatever lane it is on, so that traffic there sees it.
        # (Mixing in the cheaper keepRoute=1 fails: a keepRoute=2 move may replace the ego's
        # SUMO route, after which route-bound mapping finds no road.)
        try:
            # Searching lanes within 8 m instead of SUMO's default 100 m makes the mapping
            # about a fifth cheaper in the larger towns; farther from every lane (off the road
            # already) the wide search runs.
            libsumo.vehicle.moveToXY(EGO, "", 0, fx, fy, angle, keepRoute=2, matchThreshold=8.0)
        except libsumo.TraCIException:
            libsumo.vehicle.moveToXY(EGO, "", 0, fx, fy, angle, keepRoute=2)
        self._move_pending = True

    def step(self, ego: EgoState) -> tuple[list[Agent], list[Agent]] | None:
        """Move SUMO's ego to ``ego`` and advance one step; every second, top the traffic up.

        Returns the vehicles and the pedestrians within ``CONTEXT_RANGE`` of the ego (world
        coordinates), or None when SUMO has lost the ego: it teleports a vehicle that has
        stood still for --time-to-teleport (60 s) out of the simulation.
        """
        self._place_ego(ego)
        # simulation.step, not simulationStep: the latter's Python step-listener hook costs
        # about 10 us a step and we register no listeners.
        libsumo.simulation.step()
        self._move_pending = False
        self._steps += 1
        if EGO in libsumo.simulation.getStartingTeleportIDList():
            return None
        if self._traffic_on and self._steps % TOP_UP_STEPS == 0:
            self._top_up((ego.x, ego.y))
        return self._around(ego)

    def inject(self, p: Perception) -> None:
        """Every second, the injected misbehaviour (``hazards.py``) around perception ``p``
        of this step (the stochastic town with traffic only)."""
        if self.hazards is not None and self._traffic_on and self._steps % TOP_UP_STEPS == 0:
            self.hazards.tick(self._steps, p, self.vehicle_aggressiveness)

    @property
    def steps(self) -> int:
        """Steps since add_ego (the clock of the injected misbehaviour)."""
        return self._steps

    def _around(self, ego: EgoState) -> tuple[list[Agent], list[Agent]]:
        vehicles: list[Agent] = []
        pedestrians: list[Agent] = []
        results = libsumo.vehicle.getContextSubscriptionResults(EGO)
        for aid, r in results.items():
            if aid == EGO:
                continue
            x, y = r[_POSITION]
            if aid[0] == "p":
                pedestrians.append(_pedestrian(aid, x, y, r[_ANGLE], r[_SPEED]))
            else:
                vehicles.append(_vehicle(aid, x, y, r[_ANGLE], r[_SPEED], r[_LENGTH], r[_WIDTH]))
        self._notice(vehicles, ego)
        return vehicles, pedestrians

    def scene(self, x: float, y: float, reach: float) -> Scene:
        """The other vehicles and the pedestrians within ``reach`` m of (x, y) along x and y
        (the vehicles' front bumpers), and the state of every traffic light."""
        v, person = libsumo.vehicle, libsumo.person
        vehicles = []
        for vid in v.getIDList():
            if vid == EGO:
                continue
            vx, vy = v.getPosition(vid)
            if abs(vx - x) > reach or abs(vy - y) > reach:
                continue
            vehicles.append(
                _vehicle(
                    vid, vx, vy, v.getAngle(vid), v.getSpeed(vid), v.getLength(vid), v.getWidth(vid)
                )
            )
        pedestrians = []
        for pid in person.getIDList():
            px, py = person.getPosition(pid)
            if abs(px - x) < reach and abs(py - y) < reach:
                pedestrians.append(
                    _pedestrian(pid, px, py, person.getAngle(pid), person.getSpeed(pid))
                )
        lights = {
            tl: libsumo.trafficlight.getRedYellowGreenState(tl)
            for tl in libsumo.trafficlight.getIDList()
        }
        return Scene(tuple(vehicles), tuple(pedestrians), lights)

    def _notice(self, vehicles: list[Agent], ego: EgoState) -> None:
        """Drivers notice the ego at junctions only within their (hidden) visibility range:
        farther away, SUMO's junction model ignores it (``junctionModel.ignoreIDs``), so
        short-sighted drivers enter junctions in front of the ego."""
        for a in vehicles:
            kind = self.vehicle_type.get(a.id)
            if kind is None:
                continue
            ignore = math.hypot(a.x - ego.x, a.y - ego.y) > self.driver_visibility[kind]
            if self._ignoring.get(a.id, False) != ignore:
                libsumo.vehicle.setParameter(a.id, "junctionModel.ignoreIDs", EGO if ignore else "")
                self._ignoring[a.id] = ignore

    # -------------------------------------------------------------------------- traffic

    def spawn_vehicle(self, far_from: tuple[float, float]) -> None:
        """A background vehicle of the next driver type on a random walk, starting at least
        ``spawn_clearance`` m from ``far_from`` (and about at most ``spawn_radius``, if set;
        none when 20 draws find no such place)."""
        assert self.map is not None
        rng = self.rng
        for _ in range(20):
            edges, near = self._walk(rng, far_from)
            if not edges:
                continue
            lanes = self.map.edges[edges[0]][2]
            lane = lanes[int(rng.integers(len(lanes)))]
            end = max(0.0, self.map.lanes[lane].length - 6.0)
            lo, hi = (0.0, end) if near is None else (min(near[0], end), min(near[1], end))
            pos = float(rng.uniform(lo, hi))
            if (
                math.dist(lane_point(self.map.lanes[lane], pos), far_from)
                >= self.traffic.spawn_clearance
            ):
                break
        else:
            return  # no free spot this time; the count is topped up at the next arrival
        vid = f"v{self._spawned}"
        kind = self._spawned % len(self.driver_visibility)
        self._spawned += 1
        libsumo.route.add(f"r_{vid}", edges)
        libsumo.vehicle.add(
            vid,
            f"r_{vid}",
            typeID=f"d{kind}",
            depart="now",
            departLane=str(self.map.lanes[lane].index),
            departPos=f"{pos:.2f}",
            departSpeed="max",
        )
        self.vehicle_type[vid] = kind
        self.vehicle_aggressiveness[vid] = self.driver_aggressiveness[kind]

    def _walk(
        self, rng: np.random.Generator, ego: tuple[float, float]
    ) -> tuple[list[str], tuple[float, float] | None]:
        """A background vehicle's random walk of 300-1500 m, and the span of positions on its
        first lane to start at (None: all of it): anywhere, or with ``traffic.spawn_radius``
        from near the ego (``world.walk_near``)."""
        assert self.map is not None
        radius = self.traffic.spawn_radius
        if radius is None:
            return random_edge_walk(self.map, rng, 300.0, 1500.0), None
        return walk_near(self.map, rng, ego, radius, 300.0, 1500.0)

    def _recycle(self, ego: tuple[float, float]) -> None:
        """Remove the vehicles farther than ``traffic.recycle_radius`` from the ego (the
        top-up then spawns their replacements near it)."""
        radius = self.traffic.recycle_radius
        if radius is None:
            return
        for vid in list(self.vehicle_type):
            try:
                x, y = libsumo.vehicle.getPosition(vid)
                if math.hypot(x - ego[0], y - ego[1]) > radius:
                    libsumo.vehicle.remove(vid)
                    del self.vehicle_type[vid]
            except libsumo.TraCIException:
                del self.vehicle_type[vid]  # it arrived: forget it

    def _spawn_pedestrian(self, far_from: tuple[float, float]) -> None:
        assert self.map is not None
        rng = self.rng
        sidewalks = town_sidewalks(self.map.name)
        if len(sidewalks) < 2:
            return
        for _ in range(20):
            i, j = rng.integers(len(sidewalks), size=2)
            sidewalk, b = sidewalks[int(i)], sidewalks[int(j)].edge
            a = sidewalk.edge
            pos = float(rng.uniform(0.0, sidewalk.length))
            if a != b and math.dist(lane_point(sidewalk, pos), far_from) >= 15.0:
                break
        else:
            return  # retried at the next pedestrian top-up
        stages = libsumo.simulation.findIntermodalRoute(a, b, modes="")
        if not stages:
            return
        pid = f"p{self._persons}"
        self._persons += 1
        h = self.traffic.hazards
        if h is not None and float(rng.uniform()) < h.reckless_walker_share:
            libsumo.person.add(pid, a, pos, depart=-3, typeID=RECKLESS_WALKER)
        else:
            libsumo.person.add(pid, a, pos, depart=-3)
        for st in stages:
            libsumo.person.appendStage(pid, st)
        libsumo.person.setSpeed(pid, float(rng.uniform(*self.traffic.walk_speed)))

    def _top_up(self, ego: tuple[float, float]) -> None:
        """Top the vehicles (ego excluded, waiting insertions included) and the pedestrians
        up to their counts."""
        self._recycle(ego)
        present = libsumo.vehicle.getIDCount() - 1 + len(libsumo.simulation.getPendingVehicles())
        for _ in range(max(0, self.traffic.vehicles - present)):
            self.spawn_vehicle(ego)
        missing = self.traffic.pedestrians - libsumo.person.getIDCount()
        for _ in range(max(0, missing)):
            self._spawn_pedestrian(ego)
