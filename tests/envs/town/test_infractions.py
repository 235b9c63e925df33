"""A scripted ego commits each infraction; detection and leaderboard metrics by hand.

Leaderboard 1.0: driving score = route completion (%) x product of the coefficients of the
infractions (vehicle 0.60, pedestrian 0.50, static 0.65, red light 0.70, stop sign 0.80).
"""

from __future__ import annotations

import libsumo
import numpy as np
import pytest

from tests.envs.town.conftest import pursuit, route_of, run_until_done, straight_route


def _expected(
    info: dict, coefficient: float, route_length: float, best_s: float, tolerance: float = 1e-6
) -> None:
    """Leaderboard values for an ego whose centre got ``best_s`` m along the route (known to
    within ``tolerance`` m) before one infraction with ``coefficient``."""
    completion = 100.0 * best_s / route_length
    slack = 100.0 * tolerance / route_length
    assert info["route_completion"] == pytest.approx(completion, abs=slack)
    assert info["infraction_penalty"] == pytest.approx(coefficient)
    assert info["driving_score"] == pytest.approx(completion * coefficient, abs=slack)
    assert info["driving_score"] == pytest.approx(info["route_completion"] * coefficient)
    assert info["success"] is False


def test_drives_into_a_stopped_car(make_env) -> None:
    env = make_env(town="grid")
    edges = straight_route("grid", "major")
    env.reset(seed=0, options={"route": edges, "traffic": False})
    lane = route_of(env).lanes[0]
    libsumo.route.add("r_parked", edges)
    libsumo.vehicle.add("v_parked", "r_parked", departLane=lane.rsplit("_", 1)[1], departPos="45")
    libsumo.vehicle.setSpeed("v_parked", 0.0)
    info = run_until_done(env, lambda: pursuit(env, 8.0))
    assert info["termination"] == "collision_vehicle"
    assert info["infractions"]["collision_vehicle"] == 1
    assert sum(info["infractions"].values()) == 1
    assert info["crash"] is True
    assert info["causes"] == ["ego"] and info["loss_cause"] == "ego"
    assert info["infractions_by_others"] == {k: 0 for k in info["infractions"]}
    assert info["caused_by_others"] == 0
    assert info["reward_terms"]["terminal"] == -10.0
    # The parked car's rear is at lane position 40 m; the route starts 5 m into the lane and
    # the ego's front bumper is 2.25 m ahead of its centre, so the ego centre stops at ~32.75.
    _expected(info, 0.60, route_of(env).length, 32.75, tolerance=1.0)


def test_runs_a_red_light(make_env) -> None:
    env = make_env(town="grid")
    env.reset(seed=0, options={"route": straight_route("grid", "light"), "traffic": False})
    stop = route_of(env).stops[0]
    libsumo.trafficlight.setRedYellowGreenState(
        stop.tl, "r" * len(libsumo.trafficlight.getRedYellowGreenState(stop.tl))
    )
    info = run_until_done(env, lambda: pursuit(env, 8.0))
    assert info["termination"] == "red_light"
    assert info["infractions"]["red_light"] == 1 and sum(info["infractions"].values()) == 1
    assert info["crash"] is False
    # Crossing is detected at the step where the front bumper (2.25 m ahead of the centre)
    # passes the stop line; at 8 m/s a step moves 0.8 m.
    _expected(info, 0.70, route_of(env).length, stop.s - 2.25, tolerance=1.0)


def test_skips_a_stop_sign(make_env) -> None:
    env = make_env(town="grid")
    env.reset(seed=0, options={"route": straight_route("grid", "stop"), "traffic": False})
    stop = route_of(env).stops[0]
    info = run_until_done(env, lambda: pursuit(env, 8.0))
    assert info["termination"] == "stop_sign"
    assert info["infractions"]["stop_sign"] == 1 and sum(info["infractions"].values()) == 1
    _expected(info, 0.80, route_of(env).length, stop.s - 2.25, tolerance=1.0)


def test_stopping_at_the_stop_sign_is_no_infraction(make_env) -> None:
    env = make_env(town="grid")
    env.reset(seed=0, options={"route": straight_route("grid", "stop"), "traffic": False})
    stop = route_of(env).stops[0]

    def stop_then_go():
        front = env.perception.s + 2.25
        waiting = 0.0 < stop.s - front < 6.0 and 0 not in env.served_stops
        return pursuit(env, 0.0 if waiting else 8.0)

    info = run_until_done(env, stop_then_go)
    assert info["termination"] == "destination" and info["success"] is True
    assert info["route_completion"] == 100.0 and info["driving_score"] == 100.0
    assert sum(info["infractions"].values()) == 0
    assert info["reward_terms"]["terminal"] == 10.0


def test_leaves_the_road(make_env) -> None:
    env = make_env(town="grid")
    env.reset(seed=0, options={"route": straight_route("grid", "major"), "traffic": False})
    # Steering hard left at 6 m/s: across the oncoming lanes and the far sidewalk.
    info = run_until_done(env, lambda: np.array([0.3, 6.0], dtype=np.float32))
    assert info["termination"] == "collision_static"
    assert info["infractions"]["collision_static"] == 1 and sum(info["infractions"].values()) == 1
    assert info["crash"] is True
    _expected(info, 0.65, route_of(env).length, env.stats.best_s)


def test_hits_a_pedestrian(make_env) -> None:
    env = make_env(town="grid")
    edges = straight_route("grid", "major")
    env.reset(seed=0, options={"route": edges, "traffic": False})
    # A pedestrian standing on the ego's lane 30 m ahead (placed by moveToXY each step).
    route = route_of(env)
    x, y = route.xs[30], route.ys[30]
    libsumo.person.add("p_still", edges[0], 10.0)
    libsumo.person.appendWaitingStage("p_still", 1000.0)

    def drive():
        libsumo.person.moveToXY("p_still", "", x, y, keepRoute=2)
        return pursuit(env, 6.0)

    info = run_until_done(env, drive)
    assert info["termination"] == "collision_pedestrian"
    assert info["infractions"]["collision_pedestrian"] == 1
    # The walker's box (0.5 m) stands at s = 30 m: the ego's front bumper meets it when the
    # ego's centre is at 30 - 0.25 - 2.25 = 27.5 m.
    _expected(info, 0.50, route.length, 27.5, tolerance=1.0)


def test_a_walker_stepping_into_the_standing_ego_is_not_its_collision(make_env) -> None:
    env = make_env(town="grid")
    edges = straight_route("grid", "major")
    env.reset(seed=0, options={"route": edges, "traffic": False})
    route = route_of(env)
    libsumo.person.add("p_still", edges[0], 10.0)
    libsumo.person.appendWaitingStage("p_still", 1000.0)
    for _ in range(5):
        libsumo.person.moveToXY("p_still", "", route.xs[1], route.ys[1], keepRoute=2)
        _, _, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
        assert not terminated and info["events"] == []


def test_an_ego_standing_still_ends_blocked_when_sumo_teleports_it(make_env) -> None:
    # SUMO teleports a vehicle standing still for --time-to-teleport (60 s) out of the
    # simulation; the episode must end there as blocked, not fail on the vanished ego.
    # The mild town: in the stochastic one a distracted follower may run into the standing ego.
    env = make_env(town="suburb", weather="WetSunset", traffic="mild")
    env.reset(seed=2025)
    info = run_until_done(env, lambda: np.zeros(2, np.float32), limit=1200)
    assert info["termination"] == "blocked"
    assert {k: v for k, v in info["infractions"].items() if v} == {"blocked": 1}
    assert 59.0 <= env.time <= 61.0 and info["route_completion"] < 5.0
