"""``unrest/Town-v0``: the paper's driving task (App. D) on SUMO.

The ego is a kinematic bicycle integrated here (``dynamics.Bicycle``); every step it is placed
into SUMO with ``moveToXY`` so that the simulated traffic reacts to it, then SUMO advances
0.1 s. Collisions, traffic-rule violations, route progress, the observation, the reward and
the CARLA-leaderboard metrics are computed here from SUMO's vehicle and pedestrian states.

Action (2,): target steering angle [rad, positive left, |.| <= 0.6], target speed [m/s, 0-15].
Observation (37,): ``config.OBS_FIELDS`` lists the fields in order with units and defaults.
Reward: the paper's five terms, named in ``info["reward_terms"]``: r_speed = 1 - |v - v_desired|
/ 15 (``TownEnv.desired_speed``), r_position = -0.5 |lateral offset|, r_rotation = -|heading
error|, r_action = -0.1 when the target steering changes by more than 0.01 rad, r_terminal = +10
at the destination and -10 at a collision, red light or stop sign (0 when the route is left,
the ego is blocked or time runs out: no rule was broken).

Episode ends (terminated): destination, any collision (oriented boxes against vehicles and
pedestrians, the latter only while the ego moves; a box corner off the paved area is a static
collision), crossing a stop line on
red, crossing a stop line without having stood (<= 0.5 m/s within 8 m before it), more than
30 m from the route, no 0.5 m of progress for 90 s. Truncated: route length / 2 m/s + 60 s.
The last step's info holds the leaderboard metrics (``TownEnv.episode_metrics``).

``info["revealed"]`` is always False: the hidden driver types never become known to the ego
at a single step, so the town has no moment of revelation.

libsumo holds one simulation per process: only one ``TownEnv`` may be open per process (a
second one raises at reset); parallel environments are processes.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field, replace
from typing import Any

import gymnasium as gym
import libsumo
import numpy as np
import sumo

from unrest.envs.town.config import (
    DT,
    OBS_DIM,
    PENALTY,
    TEST_TOWNS,
    TEST_WEATHERS,
    TOWNS,
    TRAIN_TOWNS,
    TRAIN_WEATHERS,
    WEATHERS,
    EgoConfig,
    RouteConfig,
    TaskConfig,
    TrafficConfig,
    Weather,
)
from unrest.envs.town.dynamics import Bicycle
from unrest.envs.town.geometry import (
    Box,
    box_corners,
    boxes_overlap,
    off_paved,
    paved_raster,
    wrap_angle,
)
from unrest.envs.town.perception import (
    CONTEXT_RANGE,
    PEDESTRIAN_SIZE,
    STOP_SIGNAL_STATES,
    Agent,
    Perception,
    Trip,
    observe,
    perceive,
)
from unrest.envs.town.world import (
    SPACING,
    Lane,
    Route,
    StopLine,
    TownMap,
    load_map,
    net_path,
    plan_route,
    random_edge_walk,
    route_from_edges,
)

_C = libsumo.constants
_POSITION, _SPEED, _ANGLE = _C.VAR_POSITION, _C.VAR_SPEED, _C.VAR_ANGLE
_LENGTH, _WIDTH = _C.VAR_LENGTH, _C.VAR_WIDTH
_VARS = [_POSITION, _SPEED, _ANGLE, _LENGTH, _WIDTH]
_PERSON_VARS = [_POSITION, _SPEED, _ANGLE]
EGO = "ego"
RED_STATES = frozenset("rRu")  # crossing the stop line on these is running a red light

# The open simulation of this process (libsumo holds one), or None.
_ACTIVE: TownEnv | None = None


@dataclass
class EpisodeStats:
    steps: int = 0
    episode_return: float = 0.0
    best_s: float = 0.0
    last_progress_time: float = 0.0
    infractions: dict[str, int] = field(default_factory=dict)
    termination: str = ""


def lerp(bounds: tuple[float, float], t: float) -> float:
    """The point ``t`` (clipped to [0, 1]) of the way from ``bounds[0]`` to ``bounds[1]``."""
    return bounds[0] + (bounds[1] - bounds[0]) * min(1.0, max(0.0, t))


def _default_route_cfg(route_length: tuple[float, float] | None) -> RouteConfig:
    if route_length is None:
        return RouteConfig()
    # Short routes (smoke tests, demos) cannot pass three junctions: one per 100 m, up to 3.
    junctions = max(1, min(RouteConfig().min_junctions, int(route_length[0] // 100)))
    return replace(
        RouteConfig(),
        min_length=route_length[0],
        max_length=route_length[1],
        min_junctions=junctions,
    )


class TownEnv(gym.Env[np.ndarray, np.ndarray]):
    """SUMO town driving with a bicycle-model ego; see the module docstring.

    Args:
        town: a name of ``config.TOWNS``, or "train" / "test" to draw one per episode.
        weather: a name of ``config.WEATHERS``, or "train" / "test" to draw one per episode.
        render_mode: None or "rgb_array" (top-down, ego-centred; see ``render.py``).
        route_length: (min, max) m of the ego route (default ``RouteConfig``); shorter
            routes need fewer junctions (one per 100 m of the minimum, at most three).
        vehicles, pedestrians: background traffic kept in the town.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012 (gym API)

    def __init__(
        self,
        town: str = "grid",
        weather: str = "ClearNoon",
        render_mode: str | None = None,
        route_length: tuple[float, float] | None = None,
        vehicles: int | None = None,
        pedestrians: int | None = None,
        ego: EgoConfig | None = None,
        task: TaskConfig | None = None,
    ) -> None:
        towns = {"train": TRAIN_TOWNS, "test": TEST_TOWNS}.get(town, (town,))
        weathers = {"train": TRAIN_WEATHERS, "test": TEST_WEATHERS}.get(weather, (weather,))
        for t in towns:
            if t not in TOWNS:
                raise ValueError(f"unknown town {t!r}; towns: {', '.join(TOWNS)}")
        for w in weathers:
            if w not in WEATHERS:
                raise ValueError(f"unknown weather {w!r}; weathers: {', '.join(WEATHERS)}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', not {render_mode!r}")
        self.towns, self.weathers = towns, weathers
        self.render_mode = render_mode
        self.ego_cfg = ego or EgoConfig()
        self.task = task or TaskConfig()
        base = TrafficConfig()
        self.traffic = replace(
            base,
            vehicles=base.vehicles if vehicles is None else vehicles,
            pedestrians=base.pedestrians if pedestrians is None else pedestrians,
        )
        self.route_cfg = _default_route_cfg(route_length)
        hi = np.full(OBS_DIM, np.inf, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-hi, hi, dtype=np.float32)
        c = self.ego_cfg
        self.action_space = gym.spaces.Box(
            np.array([-c.max_steer, 0.0], dtype=np.float32),
            np.array([c.max_steer, c.max_speed], dtype=np.float32),
            dtype=np.float32,
        )
        self._tmpdir = tempfile.mkdtemp(prefix="unrest-town-")
        self._running = False
        self._move_pending = False  # a moveToXY was sent and no step has executed it yet
        # Episode state, set by reset().
        self.town_name = towns[0]
        self.weather: Weather = WEATHERS[weathers[0]]
        self.map: TownMap = load_map(self.town_name)
        self.route: Route | None = None
        self.ego = Bicycle(self.ego_cfg, 1.0, np.random.default_rng(0))
        self._perception: Perception | None = None
        self.stats = EpisodeStats()
        self.time = 0.0
        self.max_time = 0.0
        self._driver_visibility: list[float] = []
        self._vehicle_type: dict[str, int] = {}
        self._ignoring: dict[str, bool] = {}
        self._spawned = 0
        self._persons = 0
        self._prev_steer_target = 0.0
        self._renderer: Any = None
        self.caption = ""  # drawn under rendered frames; see set_caption
        self.profile: list[float] = []  # m/s per route point, see speed_profile
        self._paved = paved_raster(self.town_name)

    # ----------------------------------------------------------------------- simulation

    def _sumo_args(self, seed: int, types_file: str) -> list[str]:
        return [
            "-n", net_path(self.town_name),
            "-a", types_file,
            "--step-length", str(DT),
            "--seed", str(seed),
            "--no-step-log", "--no-warnings",
            "--collision.action", "none",  # the ego's collisions are ours; SUMO's cars do not crash
            "--time-to-teleport", "60",  # resolves rare gridlocks of background traffic
            "--pedestrian.model", "striping",
            "--default.speeddev", "0",  # speed factors are drawn per driver type below
        ]  # fmt: skip

    def _write_types(self, path: str) -> None:
        """Per-episode driver types (hidden from the ego), one per vehicle slot: aggressiveness
        a ~ U(0,1) drives the attributes, with independent jitter so types are not 1-D."""
        tc, w, rng = self.traffic, self.weather, self.np_random
        n = max(1, 2 * tc.vehicles)
        lines = ["<additional>"]
        self._driver_visibility = []
        for k in range(n):
            a = float(rng.uniform())
            j = rng.uniform(-0.15, 0.15, 5)
            speed_factor = lerp(tc.speed_factor, a + j[0])
            visibility = lerp(tc.visibility, 1.0 - a + j[1]) * w.visibility_scale
            tau = lerp(tc.tau, 1.0 - a + j[2])
            min_gap = lerp(tc.min_gap, 1.0 - a + j[3])
            ignore = lerp(tc.ignore_foe_prob, a * a + j[4])
            sigma = min(1.0, lerp(tc.sigma, float(rng.uniform())) + w.imperfection)
            self._driver_visibility.append(visibility)
            lines.append(
                f'<vType id="d{k}" speedFactor="{speed_factor:.3f}" tau="{tau:.3f}" '
                f'minGap="{min_gap:.3f}" sigma="{sigma:.3f}" impatience="{a:.3f}" '
                f'decel="{tc.decel * w.friction:.3f}" '
                f'emergencyDecel="{tc.emergency_decel * w.friction:.3f}" '
                f'jmIgnoreFoeProb="{ignore:.3f}" jmIgnoreFoeSpeed="8.0"/>'
            )
        c = self.ego_cfg
        lines.append(
            f'<vType id="ego_t" length="{c.length}" width="{c.width}" minGap="0.5" '
            f'decel="{c.max_decel * w.friction:.2f}" color="1,0,0"/>'
        )
        lines.append("</additional>")
        with open(path, "w") as f:
            f.write("\n".join(lines))

    def _start(self, seed: int) -> None:
        global _ACTIVE
        if _ACTIVE is not None and _ACTIVE is not self:
            raise RuntimeError(
                "another TownEnv holds this process's SUMO simulation (libsumo runs one per "
                "process): close it first, or run environments in separate processes"
            )
        os.environ.setdefault("SUMO_HOME", sumo.SUMO_HOME)
        os.makedirs(self._tmpdir, exist_ok=True)  # close() removes it; a reset may follow
        types_file = os.path.join(self._tmpdir, "types.add.xml")
        self._write_types(types_file)
        args = self._sumo_args(seed, types_file)
        if self._running:
            libsumo.load(args)
        else:
            libsumo.start(["sumo", *args])
            self._running = True
            _ACTIVE = self

    def close(self) -> None:
        global _ACTIVE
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
        if self._renderer is not None:
            self._renderer = None
        shutil.rmtree(self._tmpdir, ignore_errors=True)
        super().close()

    @property
    def running(self) -> bool:
        """Whether this env holds an open SUMO simulation."""
        return self._running

    @property
    def perception(self) -> Perception:
        """What the ego perceives now (``perception.Perception``); reset() makes the first."""
        if self._perception is None:
            raise RuntimeError("call reset() first")
        return self._perception

    @property
    def served_stops(self) -> frozenset[int]:
        """Indices of route.stops whose stop sign the ego has stood at."""
        return self.perception.served_stops

    # --------------------------------------------------------------------------- traffic

    def _lane_point(self, lane_id: str, pos: float) -> tuple[float, float]:
        shape = self.map.lanes[lane_id].shape
        left = pos
        for a, b in itertools.pairwise(shape):
            d = math.dist(a, b)
            if left <= d or b == shape[-1]:
                t = min(1.0, left / d) if d > 0 else 0.0
                return (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]))
            left -= d
        return shape[-1]

    def _spawn_vehicle(self, far_from: tuple[float, float]) -> None:
        rng = self.np_random
        for _ in range(20):
            edges = random_edge_walk(self.map, rng, 300.0, 1500.0)
            lanes = self.map.edges[edges[0]][2]
            lane = lanes[int(rng.integers(len(lanes)))]
            length = self.map.lanes[lane].length
            pos = float(rng.uniform(0.0, max(0.0, length - 6.0)))
            p = self._lane_point(lane, pos)
            if math.dist(p, far_from) >= self.traffic.spawn_clearance:
                break
        else:
            return  # no free spot this time; the count is topped up at the next arrival
        vid = f"v{self._spawned}"
        kind = self._spawned % len(self._driver_visibility)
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
        self._vehicle_type[vid] = kind

    def _spawn_pedestrian(self, far_from: tuple[float, float]) -> None:
        rng = self.np_random
        sidewalks = _sidewalks(self.town_name)
        if len(sidewalks) < 2:
            return
        for _ in range(20):
            i, j = rng.integers(len(sidewalks), size=2)
            sidewalk, b = sidewalks[int(i)], sidewalks[int(j)].edge
            a = sidewalk.edge
            pos = float(rng.uniform(0.0, sidewalk.length))
            if a != b and math.dist(self._lane_point(sidewalk.id, pos), far_from) >= 15.0:
                break
        else:
            return  # retried at the next pedestrian top-up
        stages = libsumo.simulation.findIntermodalRoute(a, b, modes="")
        if not stages:
            return
        pid = f"p{self._persons}"
        self._persons += 1
        libsumo.person.add(pid, a, pos, depart=-3)
        for st in stages:
            libsumo.person.appendStage(pid, st)
        libsumo.person.setSpeed(pid, float(rng.uniform(*self.traffic.walk_speed)))

    # ------------------------------------------------------------------------ gym API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Options: ``route`` (list of edge ids, for scripted scenarios), ``town``,
        ``weather``, ``traffic`` (False: no background vehicles or pedestrians)."""
        super().reset(seed=seed)
        try:
            return self._reset(options or {})
        except BaseException:
            self.close()
            raise

    def _reset(self, options: dict[str, Any]) -> tuple[np.ndarray, dict[str, Any]]:
        rng = self.np_random
        self.town_name = options.get("town", self.towns[int(rng.integers(len(self.towns)))])
        weather = options.get("weather", self.weathers[int(rng.integers(len(self.weathers)))])
        self.weather = WEATHERS[weather]
        self.map = load_map(self.town_name)
        self._start(int(rng.integers(2**31 - 1)))
        if "route" in options:
            self.route = route_from_edges(self.map, list(options["route"]), self.route_cfg)
        else:
            self.route = plan_route(self.map, rng, self.route_cfg)
        route = self.route
        self.profile = speed_profile(route, self.task.curve_lat_accel, self.task.comfort_decel)
        self._trip = Trip(self.map, self.weather, self.ego_cfg, route, tuple(self.profile))
        self._paved = paved_raster(self.town_name)
        self.ego = Bicycle(self.ego_cfg, self.weather.friction, rng)
        self.ego.reset(route.xs[0], route.ys[0], route.headings[0])
        self._perception = None
        self.stats = EpisodeStats()
        self.time = 0.0
        self.max_time = route.length / self.task.min_mean_speed + self.task.time_slack
        self._vehicle_type, self._ignoring = {}, {}
        self._spawned, self._persons = 0, 0
        self._prev_steer_target = 0.0

        first_lane = self.map.lanes[route.lanes[0]]
        libsumo.route.add("r_ego", list(route.edges))
        libsumo.vehicle.add(
            EGO,
            "r_ego",
            typeID="ego_t",
            depart="now",
            departLane=str(first_lane.index),
            departPos=f"{self.route_cfg.start_offset + 0.5 * self.ego_cfg.length:.2f}",
            departSpeed="0",
        )
        traffic = options.get("traffic", True)
        start = (route.xs[0], route.ys[0])
        if traffic:
            for _ in range(self.traffic.vehicles):
                self._spawn_vehicle(start)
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
        self._place_ego()
        libsumo.simulationStep()
        self._move_pending = False
        self._perceive()
        return observe(self.perception, rng), {
            "revealed": False,
            "town": self.town_name,
            "weather": weather,
        }

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._perception is None or not self._running:
            raise RuntimeError("call reset() before step()")
        try:
            return self._step(action)
        except BaseException:
            self.close()
            raise

    def _place_ego(self) -> None:
        st, half = self.ego.state, 0.5 * self.ego_cfg.length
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

    def _step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        assert self.route is not None
        route, task = self.route, self.task
        max_steer = self.ego_cfg.max_steer
        steer_target = min(max_steer, max(-max_steer, float(action[0])))
        speed_target = min(self.ego_cfg.max_speed, max(0.0, float(action[1])))
        prev_front = self.perception.s + 0.5 * self.ego_cfg.length
        self.ego.step(steer_target, speed_target)
        self._place_ego()
        # simulation.step, not simulationStep: the latter's Python step-listener hook costs
        # about 10 us a step and we register no listeners.
        libsumo.simulation.step()
        self._move_pending = False
        self.time += DT
        self.stats.steps += 1
        # SUMO teleports a vehicle that has stood still for --time-to-teleport (60 s, sooner
        # than our blocked_time): the ego leaves the simulation, and the episode ends there,
        # blocked, on the last perception (with the ego's own state and the clock moved on).
        if EGO in libsumo.simulation.getStartingTeleportIDList():
            events = ["blocked"]
            self._perception = replace(self.perception, ego=self.ego.state, time=self.time)
        else:
            if self._traffic_on:
                self._maintain_traffic()
            self._perceive()
            events = self._infractions(prev_front)
        p = self.perception

        if p.s > self.stats.best_s + task.progress_epsilon:
            self.stats.best_s = p.s
            self.stats.last_progress_time = self.time
        arrived = p.s >= route.length - 1.0
        if abs(p.lateral) > task.max_route_deviation:
            events.append("route_deviation")
        if (
            self.time - self.stats.last_progress_time > task.blocked_time
            and "blocked" not in events
        ):
            events.append("blocked")
        for e in events:
            self.stats.infractions[e] = self.stats.infractions.get(e, 0) + 1
        violation = any(e in PENALTY for e in events)
        terminated = arrived or bool(events)
        truncated = not terminated and self.time >= self.max_time

        terms = self._reward_terms(steer_target, arrived, violation)
        reward = float(sum(terms.values()))
        self.stats.episode_return += reward
        info: dict[str, Any] = {"revealed": False, "reward_terms": terms, "events": events}
        if terminated or truncated:
            self.stats.termination = (
                "destination" if arrived else (events[0] if events else "time_limit")
            )
            info.update(self.episode_metrics())
        return observe(p, self.np_random), reward, terminated, truncated, info

    def _maintain_traffic(self) -> None:
        """Every second, top the vehicles (ego excluded, waiting insertions included) and the
        pedestrians up to their counts."""
        if self.stats.steps % 10 == 0:
            ego = (self.ego.state.x, self.ego.state.y)
            present = (
                libsumo.vehicle.getIDCount() - 1 + len(libsumo.simulation.getPendingVehicles())
            )
            for _ in range(max(0, self.traffic.vehicles - present)):
                self._spawn_vehicle(ego)
            missing = self.traffic.pedestrians - libsumo.person.getIDCount()
            for _ in range(max(0, missing)):
                self._spawn_pedestrian(ego)

    # ------------------------------------------------------------------------ perception

    def _perceive(self) -> None:
        st = self.ego.state
        vehicles: list[Agent] = []
        pedestrians: list[Agent] = []
        results = libsumo.vehicle.getContextSubscriptionResults(EGO)
        for aid, r in results.items():
            if aid == EGO:
                continue
            x, y = r[_POSITION]
            yaw = math.radians(90.0 - r[_ANGLE])  # SUMO: degrees clockwise from north
            if aid[0] == "p":
                pedestrians.append(
                    Agent(aid, x, y, yaw, r[_SPEED], PEDESTRIAN_SIZE, PEDESTRIAN_SIZE)
                )
            else:
                length = r[_LENGTH]
                # SUMO reports the front bumper; our boxes are centred.
                x -= 0.5 * length * math.cos(yaw)
                y -= 0.5 * length * math.sin(yaw)
                vehicles.append(Agent(aid, x, y, yaw, r[_SPEED], length, r[_WIDTH]))
        p = perceive(
            self._trip,
            self.task,
            st,
            self.time,
            (vehicles, pedestrians),
            _light_state,
            self._perception,
        )
        self._update_visibility(p)
        self._perception = p

    def _update_visibility(self, p: Perception) -> None:
        """Drivers notice the ego at junctions only within their (hidden) visibility range:
        farther away, SUMO's junction model ignores it (``junctionModel.ignoreIDs``), so
        short-sighted drivers enter junctions in front of the ego."""
        st = self.ego.state
        for a in p.vehicles:
            kind = self._vehicle_type.get(a.id)
            if kind is None:
                continue
            ignore = math.hypot(a.x - st.x, a.y - st.y) > self._driver_visibility[kind]
            if self._ignoring.get(a.id, False) != ignore:
                libsumo.vehicle.setParameter(a.id, "junctionModel.ignoreIDs", EGO if ignore else "")
                self._ignoring[a.id] = ignore

    # ------------------------------------------------------------------- rules, reward

    def _infractions(self, prev_front: float) -> list[str]:
        assert self.route is not None
        p, st, c = self.perception, self.ego.state, self.ego_cfg
        events: list[str] = []
        ego_box: Box = (st.x, st.y, st.yaw, c.length, c.width)
        reach = 0.5 * math.hypot(c.length, c.width)
        for a in p.vehicles:
            near = math.hypot(a.x - st.x, a.y - st.y) < reach + 0.5 * math.hypot(a.length, a.width)
            if near and boxes_overlap(ego_box, a.box):
                events.append("collision_vehicle")
                break
        # A walker stepping into the standing ego is not the ego's collision: SUMO's walkers
        # do not see vehicles that stand on crossings and walk through them.
        for a in p.pedestrians if st.speed > 0.0 else ():
            if math.hypot(a.x - st.x, a.y - st.y) < reach + 0.5 and boxes_overlap(ego_box, a.box):
                events.append("collision_pedestrian")
                break
        if off_paved(self._paved, box_corners(ego_box)):
            events.append("collision_static")

        front = p.s + 0.5 * c.length
        for k, stop in enumerate(self.route.stops):
            if prev_front < stop.s <= front and abs(p.lateral) < 5.0:
                if stop.control == "light":
                    if _light_state(stop) in RED_STATES:
                        events.append("red_light")
                elif stop.control == "stop" and k not in p.served_stops:
                    events.append("stop_sign")
        return events

    def desired_speed(self) -> float:
        """v_desired of r_speed (m/s): the route's speed profile (limits, curves), lowered to
        stop ``hazard_margin`` m before a leader, pedestrian, red light or unserved stop sign
        at ``comfort_decel``."""
        p, task = self.perception, self.task
        v = self.profile[min(p.index, len(self.profile) - 1)]
        hazards = [p.leader_gap, p.pedestrian_gap]
        if p.next_stop is not None:
            dist = p.next_stop.s - (p.s + 0.5 * self.ego_cfg.length)
            if p.next_stop.control == "stop" or p.light_state in STOP_SIGNAL_STATES:
                hazards.append(dist)
        for d in hazards:
            if d < math.inf:
                v = min(v, math.sqrt(2.0 * task.comfort_decel * max(0.0, d - task.hazard_margin)))
        if p.leader is not None and p.leader_gap < 3.0 * task.hazard_margin:
            v = max(min(v, p.leader.speed), 0.0)
        return v

    def _reward_terms(
        self, steer_target: float, arrived: bool, violation: bool
    ) -> dict[str, float]:
        p, task = self.perception, self.task
        v = self.ego.state.speed
        terms = {
            "speed": 1.0 - abs(v - self.desired_speed()) / self.ego_cfg.max_speed,
            "position": -0.5 * abs(p.lateral),
            "rotation": -abs(p.heading_error),
            "action": -task.action_penalty
            if abs(steer_target - self._prev_steer_target) > task.steer_change
            else 0.0,
            "terminal": task.terminal_reward
            if arrived
            else (-task.terminal_reward if violation else 0.0),
        }
        self._prev_steer_target = steer_target
        return terms

    # -------------------------------------------------------------------------- metrics

    def episode_metrics(self) -> dict[str, Any]:
        """The CARLA leaderboard 1.0 metrics of the episode so far (RC and DS in %)."""
        assert self.route is not None
        s = self.stats
        completion = 100.0 * min(1.0, s.best_s / self.route.length) if self.route.length else 0.0
        if s.termination == "destination":
            completion = 100.0
        penalty = 1.0
        for kind, coefficient in PENALTY.items():
            penalty *= coefficient ** s.infractions.get(kind, 0)
        crash = any(s.infractions.get(k, 0) for k in PENALTY if k.startswith("collision"))
        return {
            "success": s.termination == "destination",
            "crash": bool(crash),
            "route_completion": completion,
            "infraction_penalty": penalty,
            "driving_score": completion * penalty,
            "infractions": {
                k: s.infractions.get(k, 0) for k in (*PENALTY, "route_deviation", "blocked")
            },
            "normalized_reward": s.episode_return / max(1, s.steps),
            "episode_return": s.episode_return,
            "episode_length": s.steps,
            "route_length": self.route.length,
            "termination": s.termination,
            "town": self.town_name,
            "weather": self.weather.name,
        }

    # --------------------------------------------------------------------------- render

    def set_caption(self, text: str) -> None:
        """A line drawn under the following rendered frames (e.g. the planner's u_t)."""
        self.caption = text

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from unrest.envs.town.render import TopDownRenderer

        if self._renderer is None or self._renderer.town != self.town_name:
            self._renderer = TopDownRenderer(self.town_name)
        return self._renderer.frame(self)


def _light_state(stop: StopLine) -> str:
    """The SUMO state char of the route's link at a light's stop line."""
    return libsumo.trafficlight.getRedYellowGreenState(stop.tl)[stop.link_index]


@functools.cache
def _sidewalks(town: str) -> tuple[Lane, ...]:
    """Sidewalk lanes of a town, in id order (where pedestrians start and end)."""
    town_map = load_map(town)
    return tuple(
        town_map.lanes[k] for k in sorted(town_map.lanes) if town_map.lanes[k].kind == "sidewalk"
    )


def speed_profile(route: Route, lat_accel: float, decel: float) -> list[float]:
    """Highest comfortable speed at each route point (m/s): the lane limit, curve speed
    sqrt(lat_accel / curvature), and a backward pass so that every drop is reached by braking
    at ``decel``."""
    n = len(route.xs)
    v = list(route.limits)
    for i in range(n):
        dh = wrap_angle(route.headings[min(i + 2, n - 1)] - route.headings[max(i - 2, 0)])
        curvature = abs(dh) / (4.0 * SPACING)
        if curvature > 1e-4:
            v[i] = min(v[i], math.sqrt(lat_accel / curvature))
    for i in range(n - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * decel * SPACING))
    return v
