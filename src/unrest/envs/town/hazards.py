"""Other agents' misbehaviour in the "stochastic" town, and who is to blame for an infraction.

The paper's CARLA autopilot scores a driving score of 74-75 because other drivers spoil some
of its routes: outcomes that luck decides, not the driver. ``Hazards`` injects such luck
(``config.HazardConfig``), all of it hidden from the ego and drawn from the traffic's random
stream, once a second (the traffic's top-up cadence: a few libsumo calls a second, never per
step and vehicle), where it meets the ego, as CARLA's leaderboard scenarios trigger theirs:

- distraction: a car closing in on the ego from behind in its lane looks away: SUMO's safety
  checks are switched off (speed mode 0) and it holds its speed for 2-4 s, into whatever
  stands ahead of it (the ego waiting at a light, say);
- sudden braking: the ego's leader brakes to a standstill at 5-8 m/s^2 (times the weather's
  friction) for no reason (``slowDown``);
- right-of-way violation: as the ego nears a junction where it has the right of way, the
  crossing car due there at about its time ignores right of way and red lights for 8 s
  (speed mode 7: safe speed and acceleration bounds kept, bits 3 and 4, "regard right of way"
  and "brake at red", cleared);
- driver types that drive through the first 1-4 s of a red (``jmDriveAfterRedTime``), and
  walkers who cross in front of vehicles that have the right of way (``jmIgnoreFoeProb`` 1).

Each driver is drawn for at most once an episode, with a probability scaled by ``2 a`` for its
hidden aggressiveness ``a`` (so the driver types decide who misbehaves).

``blame`` labels each infraction "ego" or "other" by this rule. Red light, stop sign, off-road
(``collision_static``), route deviation and blocked are always the ego's. A collision with a
vehicle is the other's when
  1. the ego was standing (speed < ``TaskConfig.stop_speed``): it was hit; or
  2. it was hit from behind: the other's centre is behind the ego's and it heads the ego's way
     (within 60 degrees); or
  3. the other was under an injected misbehaviour at contact (or ended one less than
     ``blame_memory`` s before): braking suddenly, distracted, or, inside a junction,
     violating right of way; or
  4. the contact is inside a junction that the ego entered holding the right of way (on a
     priority road, on a priority green "G", or from an all-way stop it had stood at) and the
     other is not a car ahead of the ego in its direction (which the ego drove into).
A collision with a walker (counted only while the ego moves) is the walker's when the ego was
slower than ``stop_speed`` (the walker stepped into it), or when it happens inside a junction
that the ego entered holding the right of way (the walker crossed against it). Everything else
is the ego's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import libsumo
import numpy as np

from unrest.envs.town.config import DT, HazardConfig, TaskConfig
from unrest.envs.town.dynamics import EgoState
from unrest.envs.town.geometry import wrap_angle
from unrest.envs.town.perception import Agent, Perception
from unrest.envs.town.world import SPACING

DEFAULT_SPEED_MODE = 31  # SUMO's default: every safety check on
BLIND_SPEED_MODE = 0  # no check: the distracted driver keeps its speed into what is ahead
VIOLATOR_SPEED_MODE = 7  # safe speed and accel/decel bounds only: ignores right of way and red
SAME_DIRECTION = 0.5  # rad, heading difference within which another car goes the ego's way
JUNCTION_RADIUS = 6.0  # m, a foe heading within this of a junction's centre goes through it
EGO_MIN_SPEED = 2.0  # m/s, the ego's time to a junction assumes at least this speed
FOE_ACCEL = 2.6  # m/s^2, SUMO's default passenger-car acceleration: a waiting foe's start
REAR_HIT_HEADING = math.pi / 3  # rad, "heads the ego's way" for a hit from behind
RECKLESS_WALKER = "walker_reckless"  # vType id of walkers who ignore vehicles' right of way

# The kinds of misbehaviour, as ``Hazards.active`` names them.
DISTRACTED, BRAKING, VIOLATING = "distracted", "braking", "violating"


def driver_type_attributes(h: HazardConfig, rng: np.random.Generator) -> str:
    """Extra vType attributes of one driver type: a red runner (a ``red_runner_share`` of the
    types) drives through the first ``red_runner_time`` s of a red at its own speed."""
    if float(rng.uniform()) >= h.red_runner_share:
        return ""
    return f' jmDriveAfterRedTime="{float(rng.uniform(*h.red_runner_time)):.2f}"'


def walker_type() -> str:
    """The vType line of reckless walkers (they cross whenever a vehicle is coming)."""
    return (
        f'<vType id="{RECKLESS_WALKER}" vClass="pedestrian" '
        'jmIgnoreFoeProb="1.0" jmIgnoreFoeSpeed="15.0"/>'
    )


@dataclass
class Misbehaviour:
    kind: str
    until: int  # step at which it ends
    speed_mode: bool  # whether it changed the speed mode (to restore at the end)


class Hazards:
    """The misbehaviour injected into one episode's traffic (see the module docstring).

    ``tick`` runs every ``period`` s on the ego's perception; each driver misbehaves at most
    once an episode, with a probability scaled by ``2 a`` for its aggressiveness ``a``."""

    def __init__(
        self, cfg: HazardConfig, rng: np.random.Generator, friction: float, period: float
    ) -> None:
        # period: s between ticks, which a rate per second is scaled by
        self.cfg, self.rng, self.friction, self.period = cfg, rng, friction, period
        self.active: dict[str, Misbehaviour] = {}  # vehicle id -> what it does now
        self.ended: dict[str, tuple[str, int]] = {}  # vehicle id -> (kind, step it ended)
        self.tried: set[str] = set()  # vehicle ids already drawn for (one draw per driver)
        self.junctions_tried: set[int] = set()  # route.stops indices drawn for
        self.started: dict[str, int] = {}  # kind -> how many were injected this episode

    @staticmethod
    def _steps(seconds: float) -> int:
        return round(seconds / DT)

    def tick(self, step: int, p: Perception, aggressiveness: dict[str, float]) -> None:
        """End the misbehaviour that is due, and draw new misbehaviour near the ego
        (``aggressiveness``: vehicle id -> its driver's a in [0, 1])."""
        for vid, m in list(self.active.items()):
            if step >= m.until:
                self._end(vid, m, step)
        try:
            self._junction(step, p, aggressiveness)
            self._follower(step, p, aggressiveness)
            self._leader(step, p, aggressiveness)
        except libsumo.TraCIException:
            pass  # the vehicle arrived or was teleported this step

    def _draw(self, a: Agent, probability: float, aggressiveness: dict[str, float]) -> bool:
        """One draw for driver ``a`` (only the first counts): misbehaves with ``probability``
        times ``2 a``."""
        agg = aggressiveness.get(a.id)
        if agg is None or a.id in self.tried:
            return False  # the ego's scripted cars, or a driver drawn for already
        self.tried.add(a.id)
        return float(self.rng.uniform()) < probability * 2.0 * agg

    def _junction(self, step: int, p: Perception, aggressiveness: dict[str, float]) -> None:
        """As the ego nears a junction where it has the right of way (a priority road, a
        priority green, an all-way stop it has stood at), a crossing car due at the junction's
        centre within ``violation_time_window`` s of the ego (a car waiting at its stop line
        from a standstill at ``FOE_ACCEL``) may ignore right of way and red lights (one draw
        per junction, at the first tick that finds such a car)."""
        h, route, st = self.cfg, p.trip.route, p.ego
        front = p.s + 0.5 * p.trip.ego.length
        # The junction the ego is in, or the next one (a stop line ahead of its front bumper).
        k, stop = next(((k, s) for k, s in enumerate(route.stops) if s.s_exit >= p.s), (-1, None))
        if stop is None or stop.s - front > h.violation_lookahead or k in self.junctions_tried:
            return
        light = p.light_state if stop is p.next_stop else ""
        allway = p.trip.town.junctions[stop.junction].type == "allway_stop"
        served = stop.control == "stop" and allway and k in p.served_stops
        if not (stop.control == "major" or light == "G" or served):
            return  # the ego must give way here anyway: no right of way to violate
        junction = p.trip.town.junctions[stop.junction]
        to_centre = stop.s - front + math.hypot(stop.x - junction.x, stop.y - junction.y)
        ego_time = max(0.0, to_centre) / max(st.speed, EGO_MIN_SPEED)
        best, best_dt = None, h.violation_time_window
        for a in p.vehicles:
            if a.id in self.tried or a.id in self.active:
                continue
            i = min(max(int(a.s / SPACING), 0), len(route.headings) - 1)
            rel = abs(wrap_angle(a.yaw - route.headings[i]))
            if rel < SAME_DIRECTION or rel > math.pi - SAME_DIRECTION:
                continue  # along our road, our way or oncoming: not crossing our path
            dx, dy = junction.x - a.x, junction.y - a.y
            dist = math.hypot(dx, dy)
            along = math.cos(a.yaw) * dx + math.sin(a.yaw) * dy
            miss = abs(math.cos(a.yaw) * dy - math.sin(a.yaw) * dx)  # m, passes the centre by
            if along <= 0.0 or miss > JUNCTION_RADIUS or dist > h.violation_range:
                continue  # not heading through the junction
            if a.speed > 1.0:
                foe_time = dist / a.speed
            elif dist < h.violation_waiting_range:
                foe_time = math.sqrt(2.0 * dist / FOE_ACCEL)
            else:
                continue  # standing far from it: in a queue
            dt = abs(foe_time - ego_time)
            if dt < best_dt:
                best, best_dt = a, dt
        if best is None:
            return  # no such car yet: looked for again at the next tick
        self.junctions_tried.add(k)
        if self._draw(best, h.violation_prob, aggressiveness):
            libsumo.vehicle.setSpeedMode(best.id, VIOLATOR_SPEED_MODE)
            self._start(best.id, VIOLATING, step + self._steps(h.violation_time), True)

    def _follower(self, step: int, p: Perception, aggressiveness: dict[str, float]) -> None:
        """A car closing in on the ego from behind in its lane may look away."""
        h, st = self.cfg, p.ego
        for a in p.vehicles:
            behind = p.s - a.s
            if not 0.0 < behind < h.distraction_range or abs(a.lateral - p.lateral) > 1.5:
                continue
            if abs(wrap_angle(a.yaw - st.yaw)) > SAME_DIRECTION:
                continue
            if a.speed - st.speed < h.distraction_closing or a.id in self.active:
                continue
            if self._draw(a, h.distraction_prob, aggressiveness):
                lo, hi = h.distraction_time
                seconds = int(self.rng.integers(round(lo), round(hi) + 1))  # whole ticks
                libsumo.vehicle.setSpeedMode(a.id, BLIND_SPEED_MODE)
                libsumo.vehicle.setSpeed(a.id, a.speed)
                self._start(a.id, DISTRACTED, step + self._steps(seconds), speed_mode=True)

    def _leader(self, step: int, p: Perception, aggressiveness: dict[str, float]) -> None:
        """The ego's leader may brake hard for no reason (a rate per second of following)."""
        h, a = self.cfg, p.leader
        if a is None or p.leader_gap > h.brake_range or a.speed < 3.0 or a.id in self.active:
            return
        if a.id in self.tried:
            return
        if float(self.rng.uniform()) >= h.brake_rate * self.period:
            return  # not this second: it stays a candidate
        if self._draw(a, 1.0, aggressiveness):
            decel = float(self.rng.uniform(*h.brake_decel)) * self.friction
            seconds = max(DT, a.speed / decel)  # to a standstill
            libsumo.vehicle.slowDown(a.id, 0.0, seconds)
            self._start(a.id, BRAKING, step + self._steps(math.ceil(seconds)), speed_mode=False)

    def _start(self, vid: str, kind: str, until: int, speed_mode: bool) -> None:
        self.active[vid] = Misbehaviour(kind, until, speed_mode)
        self.started[kind] = self.started.get(kind, 0) + 1

    def _end(self, vid: str, m: Misbehaviour, step: int) -> None:
        del self.active[vid]
        self.ended[vid] = (m.kind, step)
        if not m.speed_mode:
            return
        try:
            if m.kind == DISTRACTED:
                libsumo.vehicle.setSpeed(vid, -1.0)  # back to its own speed choice
            libsumo.vehicle.setSpeedMode(vid, DEFAULT_SPEED_MODE)
        except libsumo.TraCIException:
            pass  # it has left the simulation

    def misbehaving(self, vid: str, step: int) -> str:
        """The kind of misbehaviour ``vid`` is under at ``step`` (or ended less than
        ``blame_memory`` s before), or ""."""
        if vid in self.active:
            return self.active[vid].kind
        kind, ended = self.ended.get(vid, ("", -1))
        return kind if kind and step - ended <= self._steps(self.cfg.blame_memory) else ""


def _inside_junction(vid: str) -> bool:
    """Whether vehicle ``vid`` is on a junction's internal lane now."""
    try:
        return libsumo.vehicle.getLaneID(vid).startswith(":")
    except libsumo.TraCIException:
        return False


def blame(
    events: list[str],
    contacts: dict[str, Agent],
    ego: EgoState,
    right_of_way: bool,
    hazards: Hazards | None,
    step: int,
    task: TaskConfig,
) -> list[str]:
    """Why each of ``events`` happened: "ego", or "other:RULE" by the module docstring's
    rule (RULE: standing, hit_from_behind, braking, distracted, violating, right_of_way),
    followed by "/KIND" when the other was under another injected misbehaviour.

    ``contacts``: the agent each collision event was with; ``right_of_way``: whether the ego is
    inside a junction that it entered holding the right of way; ``hazards``: the injected
    misbehaviour (None in the mild town)."""
    reasons = []
    for e in events:
        a = contacts.get(e)
        reason = ""
        if a is not None and e == "collision_vehicle":
            dx, dy = a.x - ego.x, a.y - ego.y
            forward = dx * math.cos(ego.yaw) + dy * math.sin(ego.yaw)
            heading = abs(wrap_angle(a.yaw - ego.yaw))
            kind = hazards.misbehaving(a.id, step) if hazards is not None else ""
            if ego.speed < task.stop_speed:
                reason = "standing"
            elif forward < 0.0 and heading < REAR_HIT_HEADING:
                reason = "hit_from_behind"
            elif kind in (BRAKING, DISTRACTED) or (kind == VIOLATING and _inside_junction(a.id)):
                reason = kind
            elif right_of_way and not (forward > 0.0 and heading < SAME_DIRECTION):
                reason = "right_of_way"
            if reason and kind and kind != reason:
                reason += f"/{kind}"  # the rule, and what the other was doing
        elif a is not None and e == "collision_pedestrian":
            if ego.speed < task.stop_speed:
                reason = "standing"  # a walker into the crawling ego
            elif right_of_way:
                reason = "right_of_way"
        reasons.append(f"other:{reason}" if reason else "ego")
    return reasons
