"""The rules of ``unrest/Town-v0`` (stated in ``env.py``'s docstring): infractions, the named
reward terms, when an episode ends, and its CARLA leaderboard 1.0 metrics.

A ``Referee`` judges one episode from the ego's perceptions: ``infractions`` between two
consecutive ones, then ``judge`` adds the route-ending events, scores the step and keeps the
``EpisodeStats`` that the last step's metrics are computed from.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from unrest.envs.town.config import PENALTY, ROUTE_ENDING_EVENTS, TaskConfig
from unrest.envs.town.geometry import (
    Box,
    box_corners,
    boxes_overlap,
    off_paved,
    paved_raster,
    wrap_angle,
)
from unrest.envs.town.perception import STOP_SIGNAL_STATES, Perception, Trip
from unrest.envs.town.world import SPACING, Route, StopLine

RED_STATES = frozenset("rRu")  # crossing the stop line on these is running a red light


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


def desired_speed(p: Perception, task: TaskConfig) -> float:
    """v_desired of r_speed (m/s): the route's speed profile (limits, curves), lowered to
    stop ``hazard_margin`` m before a leader, pedestrian, red light or unserved stop sign
    at ``comfort_decel``."""
    profile = p.trip.profile
    v = profile[min(p.index, len(profile) - 1)]
    hazards = [p.leader_gap, p.pedestrian_gap]
    if p.next_stop is not None:
        dist = p.next_stop.s - (p.s + 0.5 * p.trip.ego.length)
        if p.next_stop.control == "stop" or p.light_state in STOP_SIGNAL_STATES:
            hazards.append(dist)
    for d in hazards:
        if d < math.inf:
            v = min(v, math.sqrt(2.0 * task.comfort_decel * max(0.0, d - task.hazard_margin)))
    if p.leader is not None and p.leader_gap < 3.0 * task.hazard_margin:
        v = max(min(v, p.leader.speed), 0.0)
    return v


@dataclass
class EpisodeStats:
    """The running record of an episode."""

    steps: int = 0
    episode_return: float = 0.0
    best_s: float = 0.0  # m, farthest route arc length reached
    last_progress_time: float = 0.0  # s, when best_s last grew by progress_epsilon
    infractions: dict[str, int] = field(default_factory=dict)  # event -> count
    termination: str = ""  # the event that ended the episode, "" while it runs


class Referee:
    """Judges one episode of ``trip`` under ``task``'s rules and rewards."""

    def __init__(self, trip: Trip, task: TaskConfig) -> None:
        self.trip, self.task = trip, task
        self.stats = EpisodeStats()
        self.max_time = trip.route.length / task.min_mean_speed + task.time_slack  # s
        self._paved = paved_raster(trip.town.name)
        self._prev_steer_target = 0.0  # rad, for r_action

    def infractions(
        self, previous: Perception, p: Perception, light_state: Callable[[StopLine], str]
    ) -> list[str]:
        """The infractions of the step from ``previous`` to ``p``: collisions now, and stop
        lines crossed on red (``light_state`` of the link) or at an unserved stop sign."""
        st, c = p.ego, self.trip.ego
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

        prev_front = previous.s + 0.5 * c.length
        front = p.s + 0.5 * c.length
        for k, stop in enumerate(self.trip.route.stops):
            if prev_front < stop.s <= front and abs(p.lateral) < 5.0:
                if stop.control == "light":
                    if light_state(stop) in RED_STATES:
                        events.append("red_light")
                elif stop.control == "stop" and k not in p.served_stops:
                    events.append("stop_sign")
        return events

    def judge(
        self, p: Perception, events: list[str], steer_target: float
    ) -> tuple[float, bool, bool, dict[str, Any]]:
        """Add the route-ending events to this step's ``events``, count them and score the
        step: (reward, terminated, truncated, info with the reward terms, the events and, at
        the episode's end, ``episode_metrics``)."""
        task, s = self.task, self.stats
        s.steps += 1
        if p.s > s.best_s + task.progress_epsilon:
            s.best_s = p.s
            s.last_progress_time = p.time
        arrived = p.s >= self.trip.route.length - 1.0
        if abs(p.lateral) > task.max_route_deviation:
            events.append("route_deviation")
        if p.time - s.last_progress_time > task.blocked_time and "blocked" not in events:
            events.append("blocked")
        for e in events:
            s.infractions[e] = s.infractions.get(e, 0) + 1
        violation = any(e in PENALTY for e in events)
        terminated = arrived or bool(events)
        truncated = not terminated and p.time >= self.max_time

        terms = self._reward_terms(p, steer_target, arrived, violation)
        reward = float(sum(terms.values()))
        s.episode_return += reward
        info: dict[str, Any] = {"reward_terms": terms, "events": events}
        if terminated or truncated:
            s.termination = "destination" if arrived else (events[0] if events else "time_limit")
            info.update(self.episode_metrics())
        return reward, terminated, truncated, info

    def _reward_terms(
        self, p: Perception, steer_target: float, arrived: bool, violation: bool
    ) -> dict[str, float]:
        task = self.task
        terms = {
            "speed": 1.0 - abs(p.ego.speed - desired_speed(p, task)) / self.trip.ego.max_speed,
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

    def episode_metrics(self) -> dict[str, Any]:
        """The CARLA leaderboard 1.0 metrics of the episode so far (RC and DS in %)."""
        s, route = self.stats, self.trip.route
        completion = 100.0 * min(1.0, s.best_s / route.length) if route.length else 0.0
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
            "infractions": {k: s.infractions.get(k, 0) for k in (*PENALTY, *ROUTE_ENDING_EVENTS)},
            "normalized_reward": s.episode_return / max(1, s.steps),
            "episode_return": s.episode_return,
            "episode_length": s.steps,
            "route_length": route.length,
            "termination": s.termination,
            "town": self.trip.town.name,
            "weather": self.trip.weather.name,
        }
