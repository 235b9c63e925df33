"""Evaluation throughput on the town: episodes of a fitted UNREST per CPU-minute, one env and
the policy at batch 1 ("old", ``--workers 0 --n-envs 1``, what a town evaluation ran as: one
SUMO per process) against N env processes stepped in lockstep by one batched policy ("new",
``--workers 0 --n-envs N``), in one run.

Each side is ``unrest evaluate`` in a child process on the same episodes (seeds 0..E-1), run
for E/4 and for E episodes; its CPU time is the children's rusage once it has exited (the
command, its env processes, start-up and model load included), so the machine's other load
does not count. The ratio is of the episodes past E/4 (at scale: a 3,060-episode run pays
the start-up once); the ratio with the start-up is printed and written too.
Where a step's CPU time goes is measured first, in this process: the policy's ``act`` at
batch 1 and N, the town's ``step``, and a step's round trip over a pipe (both ends).

The policy: ``--run RUN`` (a fitted run directory), else an UNREST of ``--preset`` fitted here
on a few town episodes collected with ``unrest collect`` (weights barely trained: a step's
cost does not depend on them). Target: new / old >= 3x.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import parser, report, write_result

ENV = "unrest/Town-v0"
TARGET = 3.0
CLI = [
    sys.executable,
    "-c",
    "import sys; sys.argv[0] = 'unrest'; from unrest.cli import main; main()",
]


def unrest(*args: str | Path) -> float:
    """Run ``unrest ARGS`` to its end; the CPU seconds it and its descendants used."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([*CLI, *map(str, args)], check=True, stdout=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def fit_run(work: Path, preset: str) -> Path:
    data, run = work / "town.npz", work / f"run_{preset}"
    unrest("collect", "--env", ENV, "--episodes", 6, "--out", data, "--quiet")
    steps = [f"{stage}.train.steps=20" for stage in ("returns", "policy", "truncated")]
    sets = [x for s in [*steps, "predictor.network_steps=20"] for x in ("--set", s)]
    preset_args = ["--preset", preset] if preset != "paper" else []
    unrest("fit", "--data", data, "--out", run, "--method", "unrest", *preset_args, *sets,
           "--device", "cpu", "--quiet")  # fmt: skip
    return run


def _echo(conn: Any) -> None:
    while (message := conn.recv()) is not None:
        conn.send(message)


def breakdown(run: Path, n_envs: int, steps: int = 300) -> dict[str, float]:
    """CPU ms per call of the policy's act (batch 1, batch N), the town's step, and a step's
    round trip through a pipe to another process (the action out, the step's result back)."""
    import unrest.envs
    from unrest.methods import load_policy
    from unrest.threads import apply_thread_policy

    apply_thread_policy(requested=1)
    env = unrest.envs.make(ENV)
    obs, _ = env.reset(seed=0)
    out: dict[str, float] = {}
    for n in (1, n_envs):
        policy = load_policy(run, n, "cpu", checked=True)
        policy.reset(rows=np.arange(n), seeds=np.arange(n))
        batch, rewards = np.repeat(obs[None].astype(np.float32), n, 0), np.zeros(n)
        for _ in range(20):
            policy.act(batch, rewards)
        t0 = time.process_time()
        for _ in range(steps):
            policy.act(batch, rewards)
        out[f"policy_act_batch{n}_ms"] = (time.process_time() - t0) / steps * 1e3
    action = policy.act(batch, rewards)[0]
    spent, result = 0.0, None
    for i in range(steps):
        t0 = time.process_time()
        result = env.step(action)
        spent += time.process_time() - t0
        if result[2] or result[3]:
            env.reset(seed=i)
    out["env_step_ms"] = spent / steps * 1e3
    ours, theirs = mp.Pipe()
    echo = mp.get_context("spawn").Process(target=_echo, args=(theirs,))
    echo.start()
    t0 = time.process_time()
    for _ in range(steps):
        ours.send(("step", (action,), {}))
        ours.recv()
        ours.send(("ok", result))
        ours.recv()
    ours.send(None)
    echo.join()
    # This side's cost of both messages, twice over: the env process pays as much.
    out["pipe_round_trip_ms"] = (time.process_time() - t0) / steps * 1e3
    env.close()
    return out


def rows(path: Path) -> dict[int, dict[str, Any]]:
    return {int(r["episode"]): r for r in map(json.loads, path.read_text().splitlines())}


def main() -> None:
    p = parser(__doc__ or "")
    p.add_argument("--run", type=Path, default=None, help="fitted run (default: fit one here)")
    p.add_argument("--preset", default="tiny", help="preset of the run fitted here (or paper)")
    p.add_argument("--episodes", type=int, default=48, help="E (a side also runs E/4)")
    p.add_argument("--n-envs", type=int, default=8)
    args = p.parse_args()
    if args.quick:
        args.episodes, args.n_envs = 8, 4
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        run = args.run or fit_run(work, args.preset)
        steps = breakdown(run, args.n_envs)
        print("CPU ms per call: " + ", ".join(f"{k} {v:.3f}" for k, v in steps.items()))
        sides: dict[str, dict[str, Any]] = {}
        for name, n_envs in (("old", 1), ("new", args.n_envs)):
            cpu = {}
            for episodes in (args.episodes // 4, args.episodes):
                out = work / f"{name}_{episodes}.jsonl"
                cpu[episodes] = unrest("evaluate", "--env", ENV, "--run", run,
                                       "--episodes", episodes, "--n-envs", n_envs,
                                       "--workers", 0, "--out", out, "--quiet")  # fmt: skip
            got = rows(out)
            # The first E/4 episodes again cost what the command's start-up (imports, model
            # load, SUMO and env process starts) adds: the difference is the cost of episodes
            # at scale, where 3,060 episodes make the start-up negligible.
            extra = args.episodes - args.episodes // 4
            marginal_s = cpu[args.episodes] - cpu[args.episodes // 4]
            sides[name] = {
                "workers": 0,
                "n_envs": n_envs,
                "cpu_s": cpu[args.episodes],
                "cpu_s_first_quarter": cpu[args.episodes // 4],
                "episodes": len(got),
                "steps": int(sum(r["length"] for r in got.values())),
                "episodes_per_cpu_minute": len(got) / cpu[args.episodes] * 60.0,
                "episodes_per_cpu_minute_at_scale": extra / marginal_s * 60.0,
                "returns": [got[i]["return"] for i in sorted(got)],
            }
            print(
                f"{name}: {len(got)} episodes in {cpu[args.episodes]:.1f} CPU s, "
                f"{sides[name]['episodes_per_cpu_minute']:.2f} per CPU-minute; at scale "
                f"{sides[name]['episodes_per_cpu_minute_at_scale']:.2f}"
            )
    old, new = sides["old"], sides["new"]
    ratio = new["episodes_per_cpu_minute_at_scale"] / old["episodes_per_cpu_minute_at_scale"]
    whole = new["episodes_per_cpu_minute"] / old["episodes_per_cpu_minute"]
    same = sum(a == b for a, b in zip(old["returns"], new["returns"], strict=True))
    print(f"episodes with the same return: {same} of {len(old['returns'])}")
    report("new / old episodes per CPU-minute at scale", ratio, f">= {TARGET:g}x", ratio >= TARGET)
    report(f"new / old, {args.episodes} episodes and start-up", whole, "-", None)
    write_result(
        "eval_throughput"
        + ("" if args.run or args.preset == "tiny" else f"_{args.preset}")
        + ("_quick" if args.quick else ""),
        {
            "env": ENV,
            "policy": str(args.run) if args.run else f"unrest, preset {args.preset}",
            "cpu_ms_per_call": steps,
            "old": old,
            "new": new,
            "ratio_episodes_per_cpu_minute_at_scale": ratio,
            "ratio_episodes_per_cpu_minute_with_start_up": whole,
            "same_returns": same,
            "target": f">= {TARGET:g}x episodes per CPU-minute",
            "met": ratio >= TARGET,
        },
        args.out,
    )


if __name__ == "__main__":
    main()
