"""A remedy's table from its evaluation files (FOLDER/<arm>_<method>[_s<seed>].jsonl, one per
arm, method and fit seed, every arm on the same episodes): mean DS with its 95% stratified
bootstrap CI, how the episodes' infractions split, and each arm's paired difference to the
first arm (the reference) on the same (fit seed, episode), over the fit seeds every arm of the
method has; writes the rows as JSON to --out.

    python scripts/paired_arms.py /work/dart_runs/eval --arms base dart0.1 dart0.05 \
        --out results/dart/rows.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from unrest.evaluation.statistics import interval, paired_matrix, score_matrix

KINDS = (
    "stop_sign",
    "red_light",
    "collision_vehicle",
    "collision_pedestrian",
    "route_deviation",
    "blocked",
)


def rows_of(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def seed_files(folder: Path, arm: str, method: str, episodes: int) -> dict[int, Path]:
    """{fit seed: eval/<arm>_<method>[_s<seed>].jsonl} of the files with every episode."""
    out = {}
    for path in sorted(folder.glob(f"{arm}_{method}*.jsonl")):
        stem = path.stem[len(f"{arm}_{method}") :]
        if stem and not stem.startswith("_s"):
            continue
        if len([r for r in rows_of(path) if not r.get("failed")]) >= episodes:
            out[int(stem[2:]) if stem else 0] = path
    return out


def scores(
    folder: Path, arm: str, method: str, seeds: set[int], episodes: int
) -> tuple[dict[int, dict[int, float]], list[dict]]:
    """{fit seed: {episode: DS}} and the rows of ``seeds``' files."""
    out: dict[int, dict[int, float]] = {}
    every: list[dict] = []
    for seed, path in seed_files(folder, arm, method, episodes).items():
        if seed not in seeds:
            continue
        rows = [r for r in rows_of(path) if not r.get("failed")]
        out[seed] = {int(r["episode"]): float(r["driving_score"]) for r in rows}
        every += rows
    return out, every


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("folder", type=Path, help="the evaluation files (and expert.jsonl)")
    p.add_argument("--arms", nargs="+", required=True, help="arm names, the reference first")
    p.add_argument("--methods", nargs="+", default=["bc", "dt"], help="method names")
    p.add_argument(
        "--episodes", type=int, default=100, help="a file counts once it has this many episodes"
    )
    p.add_argument("--out", type=Path, required=True, help="the rows, as JSON")
    args = p.parse_args()
    folder, arms, reference = args.folder, args.arms, args.arms[0]
    table = []
    if (folder / "expert.jsonl").exists():
        expert = rows_of(folder / "expert.jsonl")
        ex = interval(score_matrix({0: {int(r["episode"]): r["driving_score"] for r in expert}}))
        table.append({"arm": "autopilot", "method": "expert", "ds": ex.__dict__, "n": ex.n})
    for method in args.methods:
        present = [set(seed_files(folder, a, method, args.episodes)) for a in arms]
        seeds = set.intersection(*(p for p in present if p)) if any(present) else set()
        base, _ = scores(folder, reference, method, seeds, args.episodes)
        for arm in arms:
            s, rows = scores(folder, arm, method, seeds, args.episodes)
            if not s:
                continue
            est = interval(score_matrix(s))
            row = {
                "arm": arm,
                "method": method,
                "fit_seeds": sorted(s),
                "n": est.n,
                "ds": est.__dict__,
                "route_completion": sum(r["route_completion"] for r in rows) / len(rows),
                "destination": sum(bool(r["success"]) for r in rows),
                "infractions": {k: sum(r["infractions"][k] for r in rows) for k in KINDS},
                "ego_collisions_vehicle": sum(
                    r["infractions"]["collision_vehicle"]
                    - r["infractions_by_others"]["collision_vehicle"]
                    for r in rows
                ),
                "episodes_blocked": sum(r["infractions"]["blocked"] > 0 for r in rows),
            }
            if arm != reference:
                d = interval(paired_matrix(s, base))
                row["paired_vs_base"] = d.__dict__
                row["paired_vs_base_per_fit_seed"] = {
                    str(k): interval(paired_matrix({k: s[k]}, {k: base[k]})).__dict__ for k in s
                }
            table.append(row)
    args.out.write_text(json.dumps(table, indent=1) + "\n")
    header = (
        "arm", "method", "n", "DS [95% CI]", f"paired diff vs {reference} [95% CI]",
        "route completion", "destination", "stop sign", "red light",
        "collision veh (ego-caused) / ped",
        "deviation", "episodes blocked",
    )  # fmt: skip
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in table:
        ds = r["ds"]
        cells = [
            r["arm"],
            r["method"],
            str(r["n"]),
            f"{ds['mean']:.1f} [{ds['low']:.1f}, {ds['high']:.1f}]",
        ]
        if r["method"] == "expert":
            cells += ["-"] * (len(header) - len(cells))
        else:
            p, i = r.get("paired_vs_base"), r["infractions"]
            cells += [
                f"{p['mean']:+.1f} [{p['low']:+.1f}, {p['high']:+.1f}]" if p else "-",
                f"{r['route_completion']:.1f}", str(r["destination"]), str(i["stop_sign"]),
                str(i["red_light"]),
                f"{i['collision_vehicle']} ({r['ego_collisions_vehicle']})"
                f" / {i['collision_pedestrian']}",
                str(i["route_deviation"]), str(r["episodes_blocked"]),
            ]  # fmt: skip
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
