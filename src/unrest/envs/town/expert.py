"""Rule-based autopilot of ``unrest/Town-v0``, in the spirit of CARLA's Autopilot.

Privileged: it reads the env's perception (``perception.Perception``: every agent within 55 m,
lights, route) rather than the noisy 37-number observation, as CARLA's autopilot reads the
simulator. Steering is
pure pursuit on the route centreline; the target speed is the least of the route's speed
profile (limits, curves), car following (a Krauss safe speed), stopping for pedestrians, red
and yellow lights and stop signs, giving way at minor links, and braking for vehicles whose
constant-velocity prediction crosses the ego's path (outside junctions: inside one it clears
the junction rather than stand in the crossing traffic's way). Each episode draws behaviour
parameters between cautious and aggressive. The env adds its Gaussian control noise to every
action.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from unrest.envs.town.config import DT
from unrest.envs.town.env import TownEnv
from unrest.envs.town.geometry import wrap_angle
from unrest.envs.town.perception import STOP_SIGNAL_STATES, Agent, Perception
from unrest.envs.town.world import SPACING, Route, StopLine


@dataclass(frozen=True)
class Behaviour:
    """Per-episode driving style; ``aggressiveness`` 0 is cautious, 1 aggressive."""

    aggressiveness: float
    cruise: float  # fraction of the route's speed profile
    headway: float  # s, car-following time gap
    min_gap: float  # m, standstill gap to the leader
    gap_accept: float  # s, smallest time gap to a foe accepted when giving way
    decel: float  # m/s^2, planned braking
    speed_noise: float  # m/s, std of noise on the commanded speed

    @staticmethod
    def draw(rng: np.random.Generator) -> Behaviour:
        a = float(rng.uniform())
        return Behaviour(
            aggressiveness=a,
            cruise=0.8 + 0.2 * a,
            headway=1.6 - 0.6 * a,
            min_gap=4.0 - 1.5 * a,
            gap_accept=5.0 - 1.5 * a,
            decel=2.5 + 1.0 * a,
            speed_noise=0.2,
        )


# s, samples of the crossing-path check: dense enough that a crossing car at 10 m/s moves
# less than the conflict radius between two samples.
PREDICTION_TIMES = tuple(0.25 * k for k in range(1, 13))
CONFLICT_RADIUS = 3.0  # m between predicted centres that counts as a conflict
STOP_MARGIN = 1.5  # m before a stop line where the ego plans to stand
DEADLOCK_WAIT = 8.0  # s waiting at a junction after which only very near foes hold the ego


class Autopilot:
    """``act(observation) -> [target steering angle (rad), target speed (m/s)]``, decided by
    ``command`` on what ``perceive()`` returns: the env's perception of the step."""

    def __init__(self, perceive: Callable[[], Perception], seed: int | None = None) -> None:
        self.perceive = perceive
        self.rng = np.random.default_rng(seed)
        self.behaviour = Behaviour.draw(self.rng)
        self.waited = 0.0  # s spent standing before the current junction

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.behaviour = Behaviour.draw(self.rng)
        self.waited = 0.0

    def act(self, observation: np.ndarray) -> np.ndarray:
        del observation  # privileged: the env's perception is read instead
        return self.command(self.perceive())

    def command(self, p: Perception) -> np.ndarray:
        """The action for perception ``p`` (it draws the speed noise, and counts the time
        spent standing before a junction)."""
        steer = self._steer(p)
        speed = max(0.0, self._speed(p) + self.behaviour.speed_noise * float(self.rng.normal()))
        if speed < 0.3:
            speed = 0.0
        # The commands must lie in the action space, or datasets of them fail validation.
        c = p.trip.ego
        steer = min(c.max_steer, max(-c.max_steer, steer))
        return np.array([steer, min(c.max_speed, speed)], dtype=np.float32)

    def _steer(self, p: Perception) -> float:
        route, st = p.trip.route, p.ego
        wb = p.trip.ego.wheelbase
        rear_x = st.x - 0.5 * wb * math.cos(st.yaw)
        rear_y = st.y - 0.5 * wb * math.sin(st.yaw)
        lookahead = min(12.0, max(4.0, 3.0 + 0.5 * st.speed))
        i = min(len(route.xs) - 1, p.index + round((lookahead - 0.5 * wb) / SPACING))
        dx, dy = route.xs[i] - rear_x, route.ys[i] - rear_y
        alpha = wrap_angle(math.atan2(dy, dx) - st.yaw)
        dist = max(1.0, math.hypot(dx, dy))
        return math.atan2(2.0 * wb * math.sin(alpha), dist)

    def _speed(self, p: Perception) -> float:
        b, trip = self.behaviour, p.trip
        route, st = trip.route, p.ego
        decel = b.decel * trip.weather.friction
        profile = trip.profile
        v = b.cruise * profile[min(p.index + 2, len(profile) - 1)]
        front = p.s + 0.5 * trip.ego.length

        def stop_in(d: float) -> float:
            """Target speed to stand ``d`` m ahead: braking at ``decel``, or at once when
            that no longer suffices (the PID then brakes as hard as the road allows)."""
            if d <= 0.0 or st.speed * st.speed > 2.0 * 1.2 * decel * d:
                return 0.0
            return math.sqrt(2.0 * decel * d)

        if p.leader is not None:
            vl = max(0.0, p.leader.speed * math.cos(p.leader.yaw - st.yaw))
            g = p.leader_gap - b.min_gap
            bt = decel * b.headway
            v = min(v, 0.0 if g <= 0 else -bt + math.sqrt(bt * bt + vl * vl + 2.0 * decel * g))
        if p.pedestrian is not None:
            v = min(v, stop_in(p.pedestrian_gap - 3.0))
        for a in p.pedestrians:  # walkers beside the path ahead: pass them slowly
            if 0.0 < a.s - front < 15.0 and abs(a.lateral) < 4.0:
                v = min(v, 4.0)

        stop, k = self._next_junction(route, front)
        holding = False
        if stop is not None:
            d = stop.s - front
            must_stop = False
            give_way = stop.control == "yield"
            if stop.control == "light":
                state = p.light_state if stop is p.next_stop else ""
                if state in STOP_SIGNAL_STATES:
                    # Yellow: stop if it can be done at the full brake (the ego's, scaled by the
                    # friction as in dynamics.Bicycle), else clear the junction.
                    full_brake = trip.ego.max_decel * trip.weather.friction
                    can_stop = d > st.speed**2 / (2.0 * full_brake) + 0.5
                    must_stop = state not in "yY" or can_stop
                give_way = state == "g"
            elif stop.control == "stop":
                must_stop = k not in p.served_stops
                give_way = not must_stop
            if must_stop:
                v = min(v, stop_in(d - STOP_MARGIN))
                holding = d < STOP_MARGIN + 2.0
            elif give_way and d < 25.0:
                v = min(v, 4.0 + d * 0.3)
                if self._foes(p, stop, d):
                    v = min(v, stop_in(d - STOP_MARGIN))
                    holding = d < STOP_MARGIN + 2.0
        # Inside a junction the ego clears it rather than stopping in the crossing traffic's
        # way; the corridor leader still stops it for anything right in its path.
        inside = any(st_.s <= front and p.s <= st_.s_exit for st_ in route.stops)
        if not inside and self._crossing_conflict(p):
            v = 0.0
        self.waited = self.waited + DT if holding and st.speed < 0.5 else 0.0
        return v

    @staticmethod
    def _next_junction(route: Route, front: float) -> tuple[StopLine | None, int]:
        """The next stop line ahead of the ego's front bumper within 60 m, and its index."""
        for k, stop in enumerate(route.stops):
            if stop.s >= front - 0.3:
                return (stop, k) if stop.s - front < 60.0 else (None, -1)
        return None, -1

    def _foes(self, p: Perception, stop: StopLine, d: float) -> bool:
        """Vehicles that will reach the junction within the accepted gap (or are inside it),
        apart from those travelling our approach in our direction."""
        b, junction = self.behaviour, p.trip.town.junctions[stop.junction]
        jx, jy = junction.x, junction.y
        radius = 8.0
        wait_limit = self.waited > DEADLOCK_WAIT
        ego_time = (d + 2.0 * radius) / max(3.0, p.ego.speed)
        for a in p.vehicles:
            if self._same_approach(p.trip.route, a, stop):
                continue
            dx, dy = jx - a.x, jy - a.y
            dist = math.hypot(dx, dy)
            if dist > 50.0:
                continue
            toward = a.speed * (math.cos(a.yaw) * dx + math.sin(a.yaw) * dy) / max(dist, 1e-3)
            if wait_limit:
                if dist < radius + 4.0 and toward > 0.5:
                    return True
                continue
            if dist < radius and a.speed > 0.5:
                return True
            if toward > 0.5 and (dist - radius) / toward < b.gap_accept + 0.3 * ego_time:
                return True
        return False

    @staticmethod
    def _same_approach(route: Route, a: Agent, stop: StopLine) -> bool:
        i = min(max(int(a.s / SPACING), 0), len(route.headings) - 1)
        aligned = abs(wrap_angle(a.yaw - route.headings[i])) < 0.5
        return aligned and abs(a.lateral) < 4.0 and (a.s < stop.s or a.s > stop.s_exit)

    @staticmethod
    def _crossing_conflict(p: Perception) -> bool:
        """A vehicle not following our path whose constant-velocity prediction meets the
        ego's predicted position on the route within 3 s, ahead of the ego."""
        route, st = p.trip.route, p.ego
        last = len(route.xs) - 1
        for a in p.vehicles:
            if a.s <= p.s or math.hypot(a.x - st.x, a.y - st.y) > 35.0:
                continue
            i = min(max(int(a.s / SPACING), 0), last)
            rel = wrap_angle(a.yaw - route.headings[i])
            if abs(rel) < 0.5 and abs(a.lateral) < 2.5:
                continue  # a leader or follower on our lane: car following handles it
            # Lateral speed towards our path; a car that cannot reach it within the horizon
            # (parallel traffic in other lanes, cars standing beside the road) is no conflict.
            toward = -math.copysign(1.0, a.lateral) * a.speed * math.sin(rel)
            if abs(a.lateral) - CONFLICT_RADIUS > max(0.0, toward) * PREDICTION_TIMES[-1]:
                continue
            vx, vy = a.speed * math.cos(a.yaw), a.speed * math.sin(a.yaw)
            ego_speed = max(st.speed, 2.0) / SPACING
            for t in PREDICTION_TIMES:
                j = min(last, p.index + int(ego_speed * t + 0.5))
                if (
                    math.hypot(a.x + vx * t - route.xs[j], a.y + vy * t - route.ys[j])
                    < CONFLICT_RADIUS
                ):
                    return True
        return False


def make_expert(env: gym.Env, seed: int | None = None) -> Autopilot:
    """Registry factory: the autopilot of a (possibly wrapped) ``TownEnv``, reading the env's
    perception at every step."""
    town = env.unwrapped
    if not isinstance(town, TownEnv):
        raise TypeError(f"the town autopilot drives a TownEnv, not {type(town).__name__}")
    return Autopilot(lambda: town.perception, seed)
