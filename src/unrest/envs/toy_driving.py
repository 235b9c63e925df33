"""A tiny unsignalised-junction driving task: a cross vehicle of hidden type shows up mid-road.

Scene: the ego drives along a straight road from ``x = 0`` to the goal at ``x = road_length``
(100 m). At ``x = junction_x`` (60 m) a cross road meets it; the conflict box is the square
``|x - junction_x| < conflict_half`` (3 m) and ``|y| < conflict_half`` where ``y`` is the cross
vehicle's signed distance to the conflict point along its own road (positive while approaching).
Nothing else is on the road, so before the cross vehicle shows up (and after it has gone) the
ego is in a *certain* stretch where driving faster is simply better and safe.

Hidden stochastic factors, drawn at reset: the time at which the cross vehicle comes into view
(when the ego's time-to-junction ``(junction_x - x) / max(v, ttc_speed_floor)`` first drops to
``appear_ttc``, uniform in 2.2-3.0 s), its cruise speed (8-11 m/s), its arrival time (the ego's
time-to-junction at the appearance, +/- ``arrival_jitter`` = 0.2 s), and its *type*: aggressive
with probability ``p_aggressive`` = 0.5, else cautious. It appears on a course that reaches the
conflict point together with an ego that keeps its speed. Both types drive on at their cruise
speed until their time-to-conflict is ``reveal_ttc`` (1 s, about 8-11 m out); from then on

* aggressive: it does not yield and accelerates (+1.5 m/s^2) straight through the junction;
* cautious: it brakes hard to stop ``stop_distance`` (4 m) before the conflict point, waits until
  the ego has cleared the conflict box (at most ``max_wait`` = 3 s), then pulls away.

So an episode has two informative transitions: the appearance (a conflict is coming, at a random
moment) and, 11-23 steps later (median 17), the reveal of the type. In between lies the decision
window: the ego can slow down and wait for the type to show, or keep its speed and gamble. At
the reveal an ego that kept its speed can no longer stop short of the box (its braking distance
at ``b_max`` exceeds the room left), so the gamble is committed before the type is known: it wins
~1.5 s against a cautious vehicle and crashes into an aggressive one. ``info["appeared"]`` and
``info["revealed"]`` are True on exactly one step each: the step after which the cross vehicle is
first seen, and the step whose resulting observation first differs between the two types (the
cross vehicle brakes or accelerates). No crash can happen before the reveal.

Ego dynamics (1-D, ``dt`` = 0.1 s a step): action ``a = speed_cmd`` in ``[-1, 1]``. The target
speed is ``(speed_cmd + 1) / 2 * v_max`` (0-15 m/s); the acceleration ``gain * (v_target - v)``
(gain 2 1/s) plus Gaussian control noise (std ``accel_noise_std`` = 0.2 m/s^2) is clipped to
``[-b_max, a_max]`` = [-6, 3] m/s^2 and integrated; the speed stays in ``[0, v_max]``; the ego
starts at 10 m/s.

Observation (``float32[6]``):

==== ================ ==========================================================================
idx  name             meaning
==== ================ ==========================================================================
0    junction_dx      ``junction_x - ego_x`` (m): 60 at the start, negative past the conflict
                      point, -40 at the goal
1    ego_v            ego speed (m/s)
2    cross_visible    1 from the appearance until the cross vehicle is ``gone_distance`` (15 m)
                      past the conflict point, else 0
3    cross_dist       ``y`` (m); 40 (``max_cross_distance``) before it appears, -15 once gone
4    cross_v          cross vehicle speed (m/s); 0 while not visible
5    cross_accel      cross vehicle acceleration over the last step (m/s^2); 0 while not visible
==== ================ ==========================================================================

Reward terms (``_rewards``, also in ``info["reward_terms"]``): ``progress`` = ``progress_weight``
(2) x distance driven / ``road_length`` (sums to 2 over a finished episode), ``time`` =
``-time_cost`` (0.02) a step (the net reward of a step is positive only above 10 m/s, so faster
is better), ``goal`` = ``goal_bonus`` (1) on reaching the goal (terminates, ``success``),
``crash`` = ``-crash_penalty`` (5) on entering the conflict box together with the cross vehicle
(terminates, ``crash``). A finished episode returns ``3 - 0.02 * steps``. The episode is
truncated after ``max_episode_steps`` (25 s).

Expert (``make_expert``): per episode a cruise speed (uniform 8-14.5 m/s) that both styles drive
in the certain stretches, so the data's truncated returns there rank speeds; then, per episode,

* *careful* (80%): once a cross vehicle is in view and unresolved, slows at once to an approach
  speed (4-6 m/s) and plans to stop at a hold line 1.5-3 m short of the box; it goes on at its
  cruise speed once the cross vehicle clearly yields (braking and below 2-4 m/s) or has passed.
* *gambler* (20%): keeps its cruise speed through the junction, ignoring the cross vehicle.

Both styles act the same until the appearance, so nothing before it tells them apart, and in
the decision window the average (MSE) speed command of the data is the careful driver's slow-down
(mean target speed 6.3 m/s in the window, 11.2 m/s on the step before; BC on 400 episodes of
this data succeeds in every evaluation episode of the demo).

Measured with the default config (2000 mixed-expert episodes, plus 400 per forced style and type):
gambler vs cautious: success 100%, return 1.17 +/- 0.30 (0.52-1.57), 72-124 steps; gambler vs
aggressive: crash 100%, return -4.91 +/- 0.16, 42-72 steps (committed at the reveal in 100%);
careful: success 100%, return 0.86 +/- 0.25 vs cautious, 0.78 +/- 0.25 vs aggressive, 87-142
steps (it never crashes). With the same seed (same cruise speed) a lucky gamble beats the careful
driver by ~0.3. The mixed expert gambles in 22% of episodes, crashes in 11%, succeeds in 89%,
mean return 0.24; its top 50 returns (>= 1.43, the top 2.5%) are all lucky gambles and 96% of
its top 100 are, above the best careful return (1.27). A return-conditioned policy asked for the
data's top return (~1.58) gambles: expected return ~0.5 * 1.2 + 0.5 * -4.9 = -1.9, while the
careful driver at full cruise speed gets ~1.2 with no crash.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

# Cross vehicle phases.
_HIDDEN, _APPROACH, _BRAKING, _STOPPED, _RESUMING, _GOING = range(6)
OBS_DIM = 6


@dataclass(frozen=True)
class ToyDrivingConfig:
    """Geometry, dynamics and rewards of the toy junction."""

    dt: float = 0.1  # s per step
    road_length: float = 100.0  # m, start to goal along the ego road
    junction_x: float = 60.0  # m, conflict point along the ego road
    conflict_half: float = 3.0  # m, half side of the conflict box on each road
    v_max: float = 15.0  # m/s, ego target speed at speed_cmd = 1
    ego_v0: float = 10.0  # m/s, ego speed at reset
    gain: float = 2.0  # 1/s, ego speed-tracking gain
    a_max: float = 3.0  # m/s^2, strongest ego acceleration
    b_max: float = 6.0  # m/s^2, strongest ego braking
    accel_noise_std: float = 0.2  # m/s^2, Gaussian control noise on the ego acceleration
    p_aggressive: float = 0.5  # probability (unitless) that the cross vehicle is aggressive
    appear_ttc_range: tuple[float, float] = (2.2, 3.0)  # s, ego time-to-junction at appearance
    ttc_speed_floor: float = 4.0  # m/s, ego speed floor in that time-to-junction
    cross_speed_range: tuple[float, float] = (8.0, 11.0)  # m/s, cross vehicle cruise speed
    arrival_jitter: float = 0.2  # s, cross arrival time around the ego's, +/- uniform
    reveal_ttc: float = 1.0  # s, cross time-to-conflict at which the types diverge
    stop_distance: float = 4.0  # m, a cautious cross vehicle stops this far from the conflict
    max_wait: float = 3.0  # s, a stopped cautious cross vehicle waits at most this long
    aggressive_accel: float = 1.5  # m/s^2, an aggressive cross vehicle speeds up by this
    resume_accel: float = 2.0  # m/s^2, a cautious one pulls away again with this
    gone_distance: float = 15.0  # m past the conflict point where the cross vehicle leaves view
    max_cross_distance: float = 40.0  # m, cross_dist reported while no cross vehicle is seen
    progress_weight: float = 2.0  # reward units for driving the whole road
    time_cost: float = 0.02  # reward units a step
    goal_bonus: float = 1.0  # reward units on reaching the goal
    crash_penalty: float = 5.0  # reward units lost on a crash
    max_episode_steps: int = 250  # steps (25 s) before truncation


class ToyDrivingEnv(gym.Env[np.ndarray, np.ndarray]):
    """Ego vs a cross vehicle of hidden type at an unsignalised junction (module docstring)."""

    # Annotated like gymnasium's own attribute (a ClassVar would clash with it under mypy).
    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(
        self,
        config: ToyDrivingConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ):
        """``overrides``: ``ToyDrivingConfig`` fields by name (JSON-friendly env kwargs, e.g.
        ``{"p_aggressive": 0.3, "crash_penalty": 8.0}``); ranges are given as lists."""
        base = config or ToyDrivingConfig()
        unknown = sorted(set(overrides) - set(base.__dataclass_fields__))
        if unknown:
            raise TypeError(f"ToyDriving has no setting {', '.join(unknown)}")
        fixed: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()
        }
        self.config = c = replace(base, **fixed)
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        x_hi = c.road_length + c.v_max * c.dt
        big_accel = 20.0
        self._obs_low = np.array(
            [c.junction_x - x_hi, 0.0, 0.0, -c.gone_distance, 0.0, -big_accel], dtype=np.float32
        )
        self._obs_high = np.array(
            [c.junction_x, c.v_max, 1.0, c.max_cross_distance, 30.0, big_accel], dtype=np.float32
        )
        self.observation_space = spaces.Box(self._obs_low, self._obs_high, dtype=np.float32)
        self._reset_state()

    def _reset_state(self) -> None:
        c = self.config
        self._steps = 0
        self._x = 0.0
        self._v = c.ego_v0
        self.cross_aggressive = False
        self._appear_ttc = c.appear_ttc_range[0]
        self._cross_cruise = c.cross_speed_range[0]
        self._jitter = 0.0
        self._y = c.max_cross_distance
        self._cv = 0.0
        self._ca = 0.0
        self._phase = _HIDDEN
        self._wait = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``options={"cross_type": "aggressive" | "cautious"}`` fixes the type.

        The type is drawn from ``np_random`` even when fixed, so that two resets with the same
        seed and different forced types share every other random number.
        """
        super().reset(seed=seed)
        c = self.config
        self._reset_state()
        rng = self.np_random
        aggressive = bool(rng.random() < c.p_aggressive)
        forced = (options or {}).get("cross_type")
        if forced is not None:
            if forced not in ("aggressive", "cautious"):
                raise ValueError(f"cross_type must be 'aggressive' or 'cautious', not {forced!r}")
            aggressive = forced == "aggressive"
        self.cross_aggressive = aggressive
        self._appear_ttc = float(rng.uniform(*c.appear_ttc_range))
        self._cross_cruise = float(rng.uniform(*c.cross_speed_range))
        self._jitter = float(rng.uniform(-c.arrival_jitter, c.arrival_jitter))
        return self._obs(), {"cross_aggressive": aggressive}

    def _obs(self) -> np.ndarray:
        c = self.config
        if self._phase == _HIDDEN:
            cross = (0.0, c.max_cross_distance, 0.0, 0.0)
        elif self._y < -c.gone_distance:
            cross = (0.0, -c.gone_distance, 0.0, 0.0)
        else:
            cross = (1.0, self._y, self._cv, self._ca)
        obs = np.array((c.junction_x - self._x, self._v, *cross), dtype=np.float32)
        # Clipping only guards the space bounds against float round-off at the road's end.
        return np.clip(obs, self._obs_low, self._obs_high)

    def _rewards(self, x_old: float, crashed: bool, reached_goal: bool) -> dict[str, float]:
        c = self.config
        return {
            "progress": c.progress_weight * (self._x - x_old) / c.road_length,
            "time": -c.time_cost,
            "goal": c.goal_bonus if reached_goal else 0.0,
            "crash": -c.crash_penalty if crashed else 0.0,
        }

    def _step_ego(self, action: np.ndarray) -> None:
        c = self.config
        speed_cmd = min(max(float(action[0]), -1.0), 1.0)
        v_target = 0.5 * (speed_cmd + 1.0) * c.v_max
        a = c.gain * (v_target - self._v) + c.accel_noise_std * float(self.np_random.normal())
        a = min(max(a, -c.b_max), c.a_max)
        v_new = min(max(self._v + a * c.dt, 0.0), c.v_max)
        self._x += 0.5 * (self._v + v_new) * c.dt
        self._v = v_new

    def _step_cross(self, ego_cleared: bool) -> tuple[bool, bool]:
        """Advance the cross vehicle one step; (appeared, revealed) on this step."""
        c = self.config
        appeared = revealed = False
        if self._phase == _HIDDEN:
            to_conflict = c.junction_x - self._x
            ttc = to_conflict / max(self._v, c.ttc_speed_floor)
            if to_conflict > 0 and ttc <= self._appear_ttc:
                # On course to reach the conflict point when the ego would at its present speed.
                self._phase = _APPROACH
                self._cv = self._cross_cruise
                self._y = self._cv * max(ttc + self._jitter, c.reveal_ttc + 0.5)
                appeared = True
            return appeared, revealed
        if self._phase == _APPROACH and self._y <= c.reveal_ttc * self._cv:
            revealed = True
            if self.cross_aggressive:
                self._phase = _GOING
                self._ca = c.aggressive_accel
            else:
                self._phase = _BRAKING
                room = max(self._y - c.stop_distance, 0.5)
                self._ca = -self._cv * self._cv / (2.0 * room)
        elif self._phase == _STOPPED:
            self._wait += 1
            if ego_cleared or self._wait * c.dt >= c.max_wait:
                self._phase = _RESUMING
                self._ca = c.resume_accel
        elif self._phase == _RESUMING and self._cv >= self._cross_cruise:
            self._ca = 0.0
        elif self._phase == _GOING and self._y < -c.conflict_half:
            self._ca = 0.0  # through the junction: no need to push any more
        v_new = max(self._cv + self._ca * c.dt, 0.0)
        if self._phase == _RESUMING:
            v_new = min(v_new, self._cross_cruise)
        self._y -= 0.5 * (self._cv + v_new) * c.dt
        if self._phase == _BRAKING and v_new == 0.0:
            self._phase = _STOPPED
            self._ca = (v_new - self._cv) / c.dt  # what the last braking step really did
        elif self._phase == _STOPPED:
            self._ca = 0.0
        self._cv = v_new
        return appeared, revealed

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        c = self.config
        act = np.asarray(action, dtype=np.float32).reshape(-1)
        if act.shape != (1,):
            raise ValueError(f"action must have 1 entry, got shape {np.shape(action)}")
        x_old = self._x
        ego_cleared = x_old > c.junction_x + c.conflict_half
        self._step_ego(act)
        appeared, revealed = self._step_cross(ego_cleared)
        self._steps += 1
        crashed = (
            self._phase != _HIDDEN
            and abs(self._x - c.junction_x) < c.conflict_half
            and abs(self._y) < c.conflict_half
        )
        reached_goal = not crashed and self._x >= c.road_length
        terms = self._rewards(x_old, crashed, reached_goal)
        reward = sum(terms.values())
        terminated = crashed or reached_goal
        truncated = not terminated and self._steps >= c.max_episode_steps
        info: dict[str, Any] = {
            "revealed": revealed,
            "appeared": appeared,
            "reward_terms": terms,
            "cross_aggressive": self.cross_aggressive,
        }
        if terminated or truncated:
            info["success"] = reached_goal
            info["crash"] = crashed
        return self._obs(), reward, terminated, truncated, info


GAMBLER, CAREFUL = "gambler", "careful"


# Mixed into the expert's seed so that an expert and an env seeded with the same integer draw
# unrelated numbers (the same PCG64 stream would, e.g., make the bandit's good arm never pay).
_EXPERT_STREAM = 0xE4BE27


def _expert_rng(seed: int | None) -> np.random.Generator:
    return np.random.default_rng(None if seed is None else [seed, _EXPERT_STREAM])


class ToyDrivingExpert:
    """Behaviour policy: per episode a *careful* driver or a *gambler* (module docstring).

    Only observations are used (no privileged state). ``style`` fixes the style; by default it is
    drawn per episode, gambler with probability ``p_gambler``. The cruise speed and the careful
    driver's planned braking are drawn per episode too (the same for both styles), and a little
    Gaussian noise is added to every action so the data covers a neighbourhood of each style.
    """

    def __init__(
        self,
        config: ToyDrivingConfig,
        seed: int | None = None,
        *,
        p_gambler: float = 0.2,
        style: str | None = None,
        action_noise_std: float = 0.03,
    ):
        if style not in (None, GAMBLER, CAREFUL):
            raise ValueError(f"style must be None, {GAMBLER!r} or {CAREFUL!r}, not {style!r}")
        self.config = config
        self.p_gambler = p_gambler
        self.fixed_style = style
        self.action_noise_std = action_noise_std
        self._rng = _expert_rng(seed)
        self.style = CAREFUL
        self._params: dict[str, float] = {}
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self._rng = _expert_rng(seed)
        rng = self._rng
        is_gambler = bool(rng.random() < self.p_gambler)
        if self.fixed_style is not None:
            is_gambler = self.fixed_style == GAMBLER
        self.style = GAMBLER if is_gambler else CAREFUL
        # Both styles' parameters are drawn so a forced style leaves the stream unchanged.
        self._params = {
            "cruise_v": float(rng.uniform(8.0, 14.5)),  # m/s, the whole episode's speed
            "comfort_brake": float(rng.uniform(2.5, 3.5)),  # m/s^2 of the planned stop
            "hold_margin": float(rng.uniform(1.5, 3.0)),  # m short of the conflict box
            "approach_v": float(rng.uniform(4.0, 6.0)),  # m/s while a cross car is unresolved
            "sure_yield_v": float(rng.uniform(2.0, 4.0)),  # m/s, a braking cross car this slow
        }

    def target_speed(self, obs: np.ndarray) -> float:
        """The speed (m/s) this episode's driver wants in state ``obs``."""
        c, p = self.config, self._params
        if self.style == GAMBLER:
            return p["cruise_v"]
        junction_dx, visible, dist, cross_v, cross_a = (
            float(obs[0]),
            obs[2] > 0.5,
            float(obs[3]),
            float(obs[4]),
            float(obs[5]),
        )
        if not visible:  # nothing to wait for (not there yet, or gone)
            return p["cruise_v"]
        passed = dist < -(c.conflict_half + 1.0)
        # It yields once it is clearly stopping: braking and already slower than sure_yield_v.
        yielding = dist > c.conflict_half and cross_v < p["sure_yield_v"] and cross_a <= 0.0
        ego_through = junction_dx < c.conflict_half
        if passed or yielding or ego_through:
            return p["cruise_v"]
        # Unresolved: slow to the approach speed at once, and be able to stop at a hold line
        # short of the conflict box.
        to_hold = junction_dx - c.conflict_half - p["hold_margin"]
        stop_v = math.sqrt(2.0 * p["comfort_brake"] * max(to_hold, 0.0))
        return min(p["cruise_v"], p["approach_v"], stop_v)

    def act(self, observation: np.ndarray) -> np.ndarray:
        c = self.config
        speed_cmd = 2.0 * self.target_speed(observation) / c.v_max - 1.0
        noise = self._rng.normal(0.0, self.action_noise_std)
        return np.clip(np.array([speed_cmd + noise]), -1.0, 1.0).astype(np.float32)


def make_expert(env: gym.Env, seed: int | None = None) -> ToyDrivingExpert:
    """The mixed careful/gambler behaviour policy, reading the env's config if it has one."""
    config = getattr(env.unwrapped, "config", None)
    return ToyDrivingExpert(
        config if isinstance(config, ToyDrivingConfig) else ToyDrivingConfig(), seed
    )
