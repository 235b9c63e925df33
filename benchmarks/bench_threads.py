"""``unrest demo`` wall time idle and beside one and two CPU-bound processes, with
torch's default threads ("before") and with the thread policy ("after"), in one run.

Each measurement is ``unrest demo --out DIR --quiet`` in a fresh directory (an old one would
be resumed and skipped), in a child process whose environment has no OMP_NUM_THREADS,
MKL_NUM_THREADS or UNREST_THREADS. "before": ``UNREST_THREADS=default``, i.e. torch's default
of one thread per CPU in the main process and 1 in each evaluation worker, as before the
policy; "after": the policy (``--threads N`` passes ``unrest --threads N`` instead). A
competitor is ``python -c 'while True: pass'``, started ``--settle`` seconds before the demo
(so that the 1-minute load average sees it, as it sees a job already running) and killed
after it. At each load before and after run back to back.

Targets for the "after" side: idle <= 4 min; beside one competitor <= 2x idle.
Not part of ``make bench``: the full measurement runs six demos, an hour or more on a 2-core
machine (the "before" demos beside competitors are the slow ones). ``--dry-run`` prints the
plan and runs nothing.
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from common import report, write_result

SIDES = ("before", "after")
CLEARED = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "UNREST_THREADS")
IDLE_TARGET_S = 240.0
LOADED_TARGET = 2.0


def demo_command(
    args: argparse.Namespace, side: str, out: Path
) -> tuple[list[str], dict[str, str]]:
    """The child's command line and the environment entries it differs from ours by."""
    flags = ["--threads", str(args.threads)] if side == "after" and args.threads else []
    cmd = [
        sys.executable,
        "-c",
        "from unrest.cli import main; main()",
        *flags,
        "demo",
        "--out",
        str(out),
        "--task",
        args.task,
        "--episodes",
        str(args.episodes),
        "--eval-episodes",
        str(args.eval_episodes),
        "--seeds",
        args.seeds,
        "--quiet",
    ]
    return cmd, ({"UNREST_THREADS": "default"} if side == "before" else {})


@contextmanager
def competitors(n: int, settle: float) -> Iterator[None]:
    """``n`` busy loops, running ``settle`` seconds before the body and killed after it."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        if n:
            time.sleep(settle)
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def run_demo(args: argparse.Namespace, side: str, out: Path) -> dict[str, Any]:
    cmd, extra = demo_command(args, side, out)
    env = {k: v for k, v in os.environ.items() if k not in CLEARED} | extra
    load = os.getloadavg()[0]
    log = out.with_suffix(".log")
    t0 = time.perf_counter()
    with log.open("w") as f:
        rc = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    seconds = time.perf_counter() - t0
    lines = log.read_text().splitlines()
    if rc != 0:
        raise SystemExit(f"{side}: unrest demo exited {rc}:\n" + "\n".join(lines[-30:]))
    chosen = list(dict.fromkeys(line for line in lines if line.startswith("threads: ")))
    return {"seconds": seconds, "load_average_at_start": load, "threads_log": chosen}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="town", help="demo task: town (the default demo) or toy")
    p.add_argument("--episodes", type=int, default=40, help="expert episodes (demo default 40)")
    p.add_argument(
        "--eval-episodes", type=int, default=6, help="evaluation episodes per seed (default 6)"
    )
    p.add_argument("--seeds", default="2022,2023,2024", help="evaluation seeds of the demo")
    p.add_argument(
        "--competitors", default="0,1,2", help="comma-separated numbers of busy loops beside it"
    )
    p.add_argument(
        "--settle", type=float, default=60.0, help="seconds the busy loops run before a demo"
    )
    p.add_argument(
        "--threads", type=int, default=0, help="the after side's `unrest --threads` (0: policy)"
    )
    p.add_argument(
        "--out", type=Path, default=None, help="JSON path (default results/threads.json)"
    )
    p.add_argument("--dry-run", action="store_true", help="print the plan, run nothing")
    args = p.parse_args()
    loads = [int(n) for n in args.competitors.split(",")]
    root = Path(tempfile.mkdtemp(prefix="unrest-threads-")) if not args.dry_run else Path("TMP")
    plan = [(n, side, root / f"{side}_{n}") for n in loads for side in SIDES]
    for n, side, out in plan:
        cmd, extra = demo_command(args, side, out)
        env = " ".join(f"{k}={v}" for k, v in extra.items())
        print(f"{n} competitor(s), {side}: {env + ' ' if env else ''}{shlex.join(cmd)}")
    if args.dry_run:
        print(f"(dry run; each loaded demo waits {args.settle:.0f} s for its competitors)")
        return
    load = os.getloadavg()[0]
    if load > 0.5:
        print(f"warning: load average {load:.1f}: the figures need an otherwise idle machine")
    runs: dict[str, dict[str, Any]] = {}
    try:
        for n, side, out in plan:
            with competitors(n, args.settle):
                runs[f"{side}_{n}"] = r = run_demo(args, side, out)
            print(f"{n} competitor(s), {side}: {r['seconds']:.0f} s  {'; '.join(r['threads_log'])}")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    seconds = {key: r["seconds"] for key, r in runs.items()}
    print("| competitors | before s | after s | after / before |\n|---|---|---|---|")
    for n in loads:
        before, after = seconds[f"before_{n}"], seconds[f"after_{n}"]
        print(f"| {n} | {before:.0f} | {after:.0f} | {after / before:.2f} |")
    ratios = {
        f"{side}_{n}_over_idle": seconds[f"{side}_{n}"] / seconds[f"{side}_0"]
        for side in SIDES
        for n in loads
        if n and 0 in loads
    }
    for key, ratio in ratios.items():
        print(f"{key}: {ratio:.2f}x")
    met: dict[str, bool] = {}
    if "after_0" in seconds:
        met["idle"] = seconds["after_0"] <= IDLE_TARGET_S
        report("after, idle (s)", seconds["after_0"], f"<= {IDLE_TARGET_S:.0f} s", met["idle"])
    if "after_1_over_idle" in ratios:
        met["one_competitor"] = ratios["after_1_over_idle"] <= LOADED_TARGET
        target = f"<= {LOADED_TARGET:.0f}x"
        report(
            "after, 1 competitor / idle", ratios["after_1_over_idle"], target, met["one_competitor"]
        )
    write_result(
        "threads",
        {
            "demo": {k: v for k, v in vars(args).items() if k not in ("out", "dry_run")},
            "runs": runs,
            "seconds": seconds,
            "ratios": ratios,
            "targets": {"idle_s": IDLE_TARGET_S, "one_competitor_over_idle": LOADED_TARGET},
            "met": met,
        },
        args.out,
    )


if __name__ == "__main__":
    main()
