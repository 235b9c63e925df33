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

import math
from dataclasses import dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np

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
    STOP_SIGNAL_STATES,
    Agent,
    Perception,
    Trip,
    observe,
    perceive,
)
from unrest.envs.town.sumo import Simulation, light_state
from unrest.envs.town.world import (
    SPACING,
    Route,
    TownMap,
    load_map,
    plan_route,
    route_from_edges,
)

RED_STATES = frozenset("rRu")  # crossing the stop line on these is running a red light


@dataclass
class EpisodeStats:
    steps: int = 0
    episode_return: float = 0.0
    best_s: float = 0.0
    last_progress_time: float = 0.0
    infractions: dict[str, int] = field(default_factory=dict)
    termination: str = ""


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
        self.sim = Simulation(self.ego_cfg, self.traffic)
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
        self._prev_steer_target = 0.0
        self._renderer: Any = None
        self.caption = ""  # drawn under rendered frames; see set_caption
        self.profile: list[float] = []  # m/s per route point, see speed_profile
        self._paved = paved_raster(self.town_name)

    def close(self) -> None:
        self.sim.close()
        self._renderer = None
        super().close()

    @property
    def running(self) -> bool:
        """Whether this env holds an open SUMO simulation."""
        return self.sim.running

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

    # The hidden driver types, which tests check the drivers' visibility of the ego against.
    @property
    def _driver_visibility(self) -> list[float]:
        return self.sim.driver_visibility

    @property
    def _vehicle_type(self) -> dict[str, int]:
        return self.sim.vehicle_type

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
        self.sim.start(self.map, self.weather, int(rng.integers(2**31 - 1)), rng)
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
        self._prev_steer_target = 0.0
        depart = self.route_cfg.start_offset + 0.5 * self.ego_cfg.length
        agents = self.sim.add_ego(route, depart, self.ego.state, options.get("traffic", True))
        self._perceive(agents)
        return observe(self.perception, rng), {
            "revealed": False,
            "town": self.town_name,
            "weather": weather,
        }

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._perception is None or not self.sim.running:
            raise RuntimeError("call reset() before step()")
        try:
            return self._step(action)
        except BaseException:
            self.close()
            raise

    def _step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        assert self.route is not None
        route, task = self.route, self.task
        max_steer = self.ego_cfg.max_steer
        steer_target = min(max_steer, max(-max_steer, float(action[0])))
        speed_target = min(self.ego_cfg.max_speed, max(0.0, float(action[1])))
        prev_front = self.perception.s + 0.5 * self.ego_cfg.length
        self.ego.step(steer_target, speed_target)
        agents = self.sim.step(self.ego.state)
        self.time += DT
        self.stats.steps += 1
        # SUMO lost the ego (teleported for standing still 60 s, sooner than our blocked_time):
        # the episode ends there, blocked, on the last perception (with the ego's own state
        # and the clock moved on).
        if agents is None:
            events = ["blocked"]
            self._perception = replace(self.perception, ego=self.ego.state, time=self.time)
        else:
            self._perceive(agents)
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

    # ------------------------------------------------------------------------ perception

    def _perceive(self, agents: tuple[list[Agent], list[Agent]]) -> None:
        self._perception = perceive(
            self._trip,
            self.task,
            self.ego.state,
            self.time,
            agents,
            light_state,
            self._perception,
        )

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
                    if light_state(stop) in RED_STATES:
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
