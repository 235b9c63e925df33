"""Rule-based autopilot of ``unrest/Town-v0``, in the spirit of CARLA's Autopilot.

Privileged: it reads the env's perception (every agent within 55 m, lights, route) rather
than the noisy 37-number observation, as CARLA's autopilot reads the simulator. Steering is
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
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from unrest.envs.town.config import DT
from unrest.envs.town.env import TownEnv
from unrest.envs.town.geometry import wrap_angle
from unrest.envs.town.perception import STOP_SIGNAL_STATES, Agent
from unrest.envs.town.world import SPACING, StopLine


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
    """``act(observation) -> [target steering angle (rad), target speed (m/s)]``."""

    def __init__(self, env: gym.Env, seed: int | None = None) -> None:
        unwrapped = env.unwrapped
        if not isinstance(unwrapped, TownEnv):
            raise TypeError(f"the town autopilot drives a TownEnv, not {type(unwrapped).__name__}")
        self.env: TownEnv = unwrapped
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
        steer = self._steer()
        speed = max(0.0, self._speed() + self.behaviour.speed_noise * float(self.rng.normal()))
        if speed < 0.3:
            speed = 0.0
        # The commands must lie in the action space, or datasets of them fail validation.
        c = self.env.ego_cfg
        steer = min(c.max_steer, max(-c.max_steer, steer))
        return np.array([steer, min(c.max_speed, speed)], dtype=np.float32)

    def _steer(self) -> float:
        env = self.env
        route, st, p = env.route, env.ego.state, env.perception
        assert route is not None
        wb = env.ego_cfg.wheelbase
        rear_x = st.x - 0.5 * wb * math.cos(st.yaw)
        rear_y = st.y - 0.5 * wb * math.sin(st.yaw)
        lookahead = min(12.0, max(4.0, 3.0 + 0.5 * st.speed))
        i = min(len(route.xs) - 1, p.index + round((lookahead - 0.5 * wb) / SPACING))
        dx, dy = route.xs[i] - rear_x, route.ys[i] - rear_y
        alpha = wrap_angle(math.atan2(dy, dx) - st.yaw)
        dist = max(1.0, math.hypot(dx, dy))
        return math.atan2(2.0 * wb * math.sin(alpha), dist)

    def _speed(self) -> float:
        env, b = self.env, self.behaviour
        route, st, p = env.route, env.ego.state, env.perception
        assert route is not None
        decel = b.decel * env.weather.friction
        profile = p.trip.profile
        v = b.cruise * profile[min(p.index + 2, len(profile) - 1)]
        front = p.s + 0.5 * env.ego_cfg.length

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

        stop, k = self._next_junction(front)
        holding = False
        if stop is not None:
            d = stop.s - front
            must_stop = False
            give_way = stop.control == "yield"
            if stop.control == "light":
                state = env.perception.light_state if stop is p.next_stop else ""
                if state in STOP_SIGNAL_STATES:
                    # Yellow: stop if it can be done at the full brake, else clear the junction.
                    can_stop = d > st.speed**2 / (2.0 * env.ego.max_decel) + 0.5
                    must_stop = state not in "yY" or can_stop
                give_way = state == "g"
            elif stop.control == "stop":
                must_stop = k not in env.served_stops
                give_way = not must_stop
            if must_stop:
                v = min(v, stop_in(d - STOP_MARGIN))
                holding = d < STOP_MARGIN + 2.0
            elif give_way and d < 25.0:
                v = min(v, 4.0 + d * 0.3)
                if self._foes(stop, d):
                    v = min(v, stop_in(d - STOP_MARGIN))
                    holding = d < STOP_MARGIN + 2.0
        # Inside a junction the ego clears it rather than stopping in the crossing traffic's
        # way; the corridor leader still stops it for anything right in its path.
        inside = any(st_.s <= front and p.s <= st_.s_exit for st_ in route.stops)
        if not inside and self._crossing_conflict():
            v = 0.0
        self.waited = self.waited + DT if holding and st.speed < 0.5 else 0.0
        return v

    def _next_junction(self, front: float) -> tuple[StopLine | None, int]:
        """The next stop line ahead of the ego's front bumper within 60 m, and its index."""
        route = self.env.route
        assert route is not None
        for k, stop in enumerate(route.stops):
            if stop.s >= front - 0.3:
                return (stop, k) if stop.s - front < 60.0 else (None, -1)
        return None, -1

    def _foes(self, stop: StopLine, d: float) -> bool:
        """Vehicles that will reach the junction within the accepted gap (or are inside it),
        apart from those travelling our approach in our direction."""
        env, b = self.env, self.behaviour
        route, p = env.route, env.perception
        assert route is not None
        jx, jy = env.map.junctions[stop.junction].x, env.map.junctions[stop.junction].y
        radius = 8.0
        wait_limit = self.waited > DEADLOCK_WAIT
        ego_time = (d + 2.0 * radius) / max(3.0, env.ego.state.speed)
        for a in p.vehicles:
            if self._same_approach(a, stop):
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

    def _same_approach(self, a: Agent, stop: StopLine) -> bool:
        route = self.env.route
        assert route is not None
        i = min(max(int(a.s / SPACING), 0), len(route.headings) - 1)
        aligned = abs(wrap_angle(a.yaw - route.headings[i])) < 0.5
        return aligned and abs(a.lateral) < 4.0 and (a.s < stop.s or a.s > stop.s_exit)

    def _crossing_conflict(self) -> bool:
        """A vehicle not following our path whose constant-velocity prediction meets the
        ego's predicted position on the route within 3 s, ahead of the ego."""
        env = self.env
        route, st, p = env.route, env.ego.state, env.perception
        assert route is not None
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
    """Registry factory: the autopilot of a (possibly wrapped) ``TownEnv``."""
    return Autopilot(env, seed)
