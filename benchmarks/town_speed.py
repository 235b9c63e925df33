"""Steps per second of ``unrest/Town-v0`` per town, beside raw SUMO stepping with the same traffic.

Usage:
    .venv/bin/python benchmarks/town_speed.py [--steps 3000] [--repeat 3] [--towns grid,spider]
    .venv/bin/python benchmarks/town_speed.py --scores --episodes 10   # expert driving scores
    .venv/bin/python benchmarks/town_speed.py --traffic mild   # the first release's town

"env" runs the full step (bicycle model, moveToXY, SUMO step, perception, infraction checks,
reward, 37-number observation) and the autopilot's ``act``, episode resets included; "raw" runs
``simulationStep`` on the same episode's traffic (the ego left to SUMO, vehicles topped up every
second as the env does). libsumo runs in this thread, so steps per CPU-second of this process
are steps per second on a core of its own: the per-core figure, unaffected by other processes on
a shared machine (wall-clock rates are reported beside it). Writes
``benchmarks/results/town_speed.json`` (the ``--scores`` table goes to ``town_scores.json``;
with ``--traffic mild``, ``town_speed_mild.json`` / ``town_scores_mild.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import libsumo
import numpy as np

from unrest.envs.town import TRAIN_TOWNS, TRAIN_WEATHERS, TownEnv, make_expert
from unrest.envs.town.config import TEST_TOWNS, TEST_WEATHERS, TOWNS

RESULTS = Path(__file__).resolve().parent / "results"


def _rates(steps: int, wall: float, cpu: float) -> tuple[float, float]:
    return steps / wall, steps / cpu


def env_speed(town: str, steps: int, seed: int, traffic: str) -> tuple[float, float, float]:
    """(steps per wall-second, steps per CPU-second, mean vehicle count) of env.step +
    expert.act over ``steps`` steps."""
    env = TownEnv(town=town, weather="ClearNoon", traffic=traffic)
    try:
        expert = make_expert(env, seed)
        obs, _ = env.reset(seed=seed)
        vehicles, done, episode = 0, 0, 0
        wall, cpu = time.perf_counter(), time.process_time()
        while done < steps:
            obs, _, terminated, truncated, _ = env.step(expert.act(obs))
            done += 1
            if done % 100 == 0:
                vehicles += libsumo.vehicle.getIDCount() - 1
            if terminated or truncated:
                episode += 1
                obs, _ = env.reset(seed=seed + episode)
                expert.reset(seed + episode)
        rates = _rates(steps, time.perf_counter() - wall, time.process_time() - cpu)
        return (*rates, vehicles / max(1, steps // 100))
    finally:
        env.close()


def raw_speed(town: str, steps: int, seed: int, traffic: str) -> tuple[float, float, float]:
    """(steps per wall-second, steps per CPU-second, mean vehicle count) of bare
    ``simulationStep`` on the env's traffic."""
    env = TownEnv(town=town, weather="ClearNoon", traffic=traffic)
    try:
        env.reset(seed=seed)
        ego = (env.ego.state.x, env.ego.state.y)
        vehicles = 0
        wall, cpu = time.perf_counter(), time.process_time()
        for k in range(steps):
            libsumo.simulationStep()
            if k % 10 == 0:
                present = libsumo.vehicle.getIDCount() - 1
                for _ in range(env.traffic.vehicles - present):
                    env.sim.spawn_vehicle(ego)
            if k % 100 == 0:
                vehicles += libsumo.vehicle.getIDCount() - 1
        rates = _rates(steps, time.perf_counter() - wall, time.process_time() - cpu)
        return (*rates, vehicles / max(1, steps // 100))
    finally:
        env.close()


def speed_table(
    towns: list[str], steps: int, seed: int, repeat: int, traffic: str
) -> list[dict[str, float | str]]:
    rows: list[dict[str, float | str]] = []
    names = ("town", "env /core", "raw /core", "overhead us", "env wall", "raw wall", "vehicles")
    print(" ".join([f"{names[0]:10s}", *(f"{n:>11s}" for n in names[1:])]))
    for town in towns:
        # Best of ``repeat`` runs each (by CPU rate): the run least disturbed by the machine.
        env_wall, env_cpu, env_veh = max(
            (env_speed(town, steps, seed, traffic) for _ in range(repeat)), key=lambda r: r[1]
        )
        raw_wall, raw_cpu, raw_veh = max(
            (raw_speed(town, steps, seed, traffic) for _ in range(repeat)), key=lambda r: r[1]
        )
        overhead = 1e6 / env_cpu - 1e6 / raw_cpu
        rows.append(
            {
                "town": town,
                "traffic": traffic,
                "env_steps_per_cpu_s": round(env_cpu, 1),
                "raw_steps_per_cpu_s": round(raw_cpu, 1),
                "overhead_cpu_us_per_step": round(overhead, 1),
                "env_steps_per_wall_s": round(env_wall, 1),
                "raw_steps_per_wall_s": round(raw_wall, 1),
                "vehicles_env": round(env_veh, 1),
                "vehicles_raw": round(raw_veh, 1),
                "load_average_1min": round(os.getloadavg()[0], 2),
            }
        )
        print(
            f"{town:10s} {env_cpu:11.0f} {raw_cpu:11.0f} {overhead:11.0f} "
            f"{env_wall:11.0f} {raw_wall:11.0f} {env_veh:11.1f}",
            flush=True,
        )
    return rows


def score_table(
    towns: list[str], weathers: list[str], episodes: int, seed: int, traffic: str
) -> list[dict[str, object]]:
    """The autopilot's leaderboard metrics per town and weather (episode i uses seed + i)."""
    rows: list[dict[str, object]] = []
    print(f"{'town':10s} {'weather':15s} {'DS':>12s} {'RC':>6s} {'P':>5s} {'success':>8s}  ends")
    for town in towns:
        env = TownEnv(town=town, traffic=traffic)
        try:
            expert = make_expert(env, seed)
            for weather in weathers:
                infos = []
                for i in range(episodes):
                    obs, _ = env.reset(seed=seed + i, options={"weather": weather})
                    expert.reset(seed + i)
                    while True:
                        obs, _, terminated, truncated, info = env.step(expert.act(obs))
                        if terminated or truncated:
                            break
                    infos.append(info)
                ds = np.array([r["driving_score"] for r in infos])
                ends: dict[str, int] = {}
                for r in infos:
                    ends[r["termination"]] = ends.get(r["termination"], 0) + 1
                row = {
                    "town": town,
                    "weather": weather,
                    "traffic": traffic,
                    "episodes": episodes,
                    "driving_score": float(ds.mean()),
                    "driving_score_std": float(ds.std()),
                    "route_completion": float(np.mean([r["route_completion"] for r in infos])),
                    "infraction_penalty": float(np.mean([r["infraction_penalty"] for r in infos])),
                    "success_rate": float(np.mean([r["success"] for r in infos])),
                    "normalized_reward": float(np.mean([r["normalized_reward"] for r in infos])),
                    "caused_by_others": int(sum(r["caused_by_others"] for r in infos)),
                    "terminations": ends,
                }
                rows.append(row)
                print(
                    f"{town:10s} {weather:15s} {ds.mean():5.1f} +- {ds.std():4.1f} "
                    f"{row['route_completion']:6.1f} {row['infraction_penalty']:5.2f} "
                    f"{row['success_rate']:8.2f}  {ends}",
                    flush=True,
                )
        finally:
            env.close()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--repeat", type=int, default=3, help="report the best of N runs")
    parser.add_argument("--towns", default=",".join(TOWNS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scores", action="store_true", help="expert driving scores instead")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--traffic", default="stochastic", help="stochastic or mild")
    args = parser.parse_args()
    suffix = "" if args.traffic == "stochastic" else f"_{args.traffic}"
    towns = args.towns.split(",")
    RESULTS.mkdir(parents=True, exist_ok=True)
    if args.scores:
        train = [t for t in towns if t in TRAIN_TOWNS]
        test = [t for t in towns if t in TEST_TOWNS]
        rows = score_table(train, list(TRAIN_WEATHERS), args.episodes, args.seed, args.traffic)
        rows += score_table(test, list(TEST_WEATHERS), args.episodes, args.seed, args.traffic)
        (RESULTS / f"town_scores{suffix}.json").write_text(json.dumps(rows, indent=2) + "\n")
    else:
        rows_speed = speed_table(towns, args.steps, args.seed, args.repeat, args.traffic)
        out = RESULTS / f"town_speed{suffix}.json"
        out.write_text(json.dumps(rows_speed, indent=2) + "\n")


if __name__ == "__main__":
    main()
