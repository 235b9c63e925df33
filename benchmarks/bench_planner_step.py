"""Item 3: one planner step, UNREST ``act`` against DT ``act`` on the same trunk.

Both planners are built at the paper's size (4 layers, 8 heads, 128 embedding, 5 past steps
kept) with random weights (the cost of a step does not depend on the weights) and driven
through the same stream of driving-like states on one thread (``torch.set_num_threads(1)``).
UNREST's step adds to DT's: the uncertainty predictor (mean u of the 5 nearest of
``--predictor-states`` dataset states, the default backend) and, at every reset of the
return span (after an uncertain step, when the span runs out, and at t = 1), the
truncated-return predictor. ``--uncertain-share`` sets eps as that quantile of the
predictor's u, so about that share of steps is uncertain.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from common import parser, percentiles_ms, report, write_result
from data import driving_states
from unrest.config import GPTConfig, PlannerConfig
from unrest.data.episode import ActionSpec, NormStats
from unrest.models.decision import DecisionSpec, DecisionTransformer
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer
from unrest.planning.planner import BatchPlanner
from unrest.uncertainty.predictors import KNNPredictor

OBS, ACT = 37, 2


def planners(gpt: GPTConfig, n_states: int, uncertain_share: float) -> dict[str, Any]:
    torch.manual_seed(0)
    spec = ActionSpec(kind="box", dim=ACT, low=(-1.0, -1.0), high=(1.0, 1.0))
    norm = NormStats(np.zeros(OBS, np.float32), np.ones(OBS, np.float32), 1.0)
    common = {"obs_dim": OBS, "act_dim": ACT, "discrete": False, "context": 10, "gpt": gpt}
    unrest_policy = DecisionTransformer(
        DecisionSpec(condition="segmented", use_global_return=True, **common)  # type: ignore[arg-type]
    ).eval()
    dt_policy = DecisionTransformer(DecisionSpec(condition="return_to_go", **common)).eval()  # type: ignore[arg-type]
    truncated = ReturnTransformer(
        ReturnModelSpec(
            obs_dim=OBS,
            act_dim=ACT,
            context=10,
            read_at="state",
            n_members=1,
            gpt=gpt,
            span_horizon=100,
        )
    ).eval()
    rng = np.random.default_rng(0)
    states = driving_states(n_states, OBS, rng)
    u = rng.exponential(size=n_states).astype(np.float32)
    t0 = time.perf_counter()
    probe = KNNPredictor(states, u, eps=0.0, neighbours=5)
    build_s = time.perf_counter() - t0
    # eps so that about ``uncertain_share`` of fresh states score above it
    scores = probe.score(driving_states(2000, OBS, np.random.default_rng(7)))
    probe.eps = float(np.quantile(scores, 1.0 - uncertain_share))
    cfg = PlannerConfig()
    return {
        "unrest": BatchPlanner(
            unrest_policy,
            norm,
            spec,
            cfg,
            default_target=50.0,
            truncated=truncated,
            predictor=probe,
        ),
        "dt": BatchPlanner(dt_policy, norm, spec, cfg, default_target=50.0),
        "predictor_backend": getattr(probe, "backend", "kdtree"),
        "predictor_build_s": build_s,
        "eps": probe.eps,
    }


def drive_pair(
    planners_: dict[str, BatchPlanner], obs: np.ndarray, rewards: np.ndarray, episode: int
) -> dict[str, np.ndarray]:
    """Step both planners through the same states, alternating DT and UNREST step by step,
    so that the machine's load (shared here) falls on both alike."""
    times = {name: np.empty(len(obs)) for name in planners_}
    uncertain = 0
    for t in range(len(obs)):
        for name, planner in planners_.items():
            if t % episode == 0:
                planner.reset()
            t0 = time.perf_counter()
            planner.act(obs[t : t + 1], rewards[t : t + 1])
            times[name][t] = time.perf_counter() - t0
        uncertain += int(planners_["unrest"].info["uncertain"][0])
    planners_["unrest"].info["share_uncertain"] = np.array([uncertain / len(obs)])
    return times


def measure(built: dict[str, Any], obs: np.ndarray, rewards: np.ndarray, episode: int) -> Any:
    pair = {"dt": built["dt"], "unrest": built["unrest"]}
    drive_pair(pair, obs[:50], rewards[:50], episode)  # warm both
    times = drive_pair(pair, obs, rewards, episode)
    stats = {name: percentiles_ms(t) for name, t in times.items()}
    share = float(built["unrest"].info["share_uncertain"][0])
    return stats, share


def main() -> None:
    p = parser(__doc__ or "")
    p.add_argument("--steps", type=int, default=1200)
    p.add_argument("--episode", type=int, default=500, help="steps between resets")
    p.add_argument("--predictor-states", type=int, default=1_000_000)
    p.add_argument("--uncertain-shares", type=float, nargs="+", default=[0.0, 0.2])
    args = p.parse_args()
    if args.quick:
        args.steps, args.predictor_states = 300, 100_000
    torch.set_num_threads(1)  # the setting: one CPU core
    gpt = GPTConfig()
    built = planners(gpt, args.predictor_states, args.uncertain_shares[0])
    predictor = built["unrest"].predictor
    fresh = predictor.score(driving_states(2000, OBS, np.random.default_rng(7)))
    rng = np.random.default_rng(3)
    obs = driving_states(args.steps, OBS, rng)
    rewards = rng.normal(size=args.steps)
    scenarios = []
    for share in args.uncertain_shares:
        # eps so that about ``share`` of fresh states score above it
        predictor.eps = float(np.quantile(fresh, 1.0 - share)) if share > 0 else float("inf")
        stats, got_share = measure(built, obs, rewards, args.episode)
        ratio_mean = stats["unrest"]["mean_ms"] / stats["dt"]["mean_ms"]
        print(f"-- about {share:.0%} uncertain steps (measured {got_share:.2f})")
        for name, s in stats.items():
            print(
                f"{name:>6} act: p50 {s['p50_ms']:.3f} ms  p99 {s['p99_ms']:.3f} ms  "
                f"mean {s['mean_ms']:.3f} ms"
            )
        report("UNREST / DT act (mean)", ratio_mean, "<= 1.2x", ratio_mean <= 1.2)
        report("UNREST act p99 (ms)", stats["unrest"]["p99_ms"], "<= 5 ms", None)
        scenarios.append(
            {
                "uncertain_share_asked": share,
                "share_uncertain": got_share,
                "dt": stats["dt"],
                "unrest": stats["unrest"],
                "ratio_mean": ratio_mean,
                "ratio_p50": stats["unrest"]["p50_ms"] / stats["dt"]["p50_ms"],
                "met": ratio_mean <= 1.2 and stats["unrest"]["p99_ms"] <= 5.0,
            }
        )
    print(f"predictor: {built['predictor_backend']}, built in {built['predictor_build_s']:.1f} s")
    write_result(
        "planner_step" + ("_quick" if args.quick else ""),
        {
            "model": {"n_layer": gpt.n_layer, "n_head": gpt.n_head, "n_embd": gpt.n_embd},
            "threads": torch.get_num_threads(),
            "steps": args.steps,
            "predictor_states": args.predictor_states,
            "predictor_backend": built["predictor_backend"],
            "predictor_build_s": built["predictor_build_s"],
            "scenarios": scenarios,
            "target": "<= 1.2x; p99 <= 5 ms on one core",
            "met": all(s["met"] for s in scenarios),
        },
        args.out,
    )


if __name__ == "__main__":
    main()
