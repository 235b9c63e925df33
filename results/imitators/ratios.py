"""Issue 24's measure from a benchmark's all_episodes.csv: per scenario, each entry's mean
driving score as a share of the autopilot's on the same episodes, with a 95% bootstrap CI
(episodes resampled within each training seed, the same draw for the entry and the autopilot,
2,000 resamples), and whether it reaches 80%.

    python results/imitators/ratios.py results/imitators/context1/all_episodes.csv
"""

from __future__ import annotations

import csv
import sys
from collections import defaultdict

import numpy as np

EXPERT = "Expert (autopilot)"
TARGET = 0.8


def main() -> None:
    scores: dict[tuple[str, str, str], dict[str, float]] = defaultdict(dict)
    for row in csv.DictReader(open(sys.argv[1])):
        key = f"{row['weather']}/{row['episode']}"
        scores[(row["scenario"], row["entry"], row["train_seed"])][key] = float(row["driving_score"])
    rng = np.random.default_rng(0)
    print("| scenario | entry | entry DS | autopilot DS | share [95% CI] | reaches 80% |")
    print("|---|---|---|---|---|---|")
    for scenario in sorted({k[0] for k in scores}, reverse=True):
        entries = sorted({k[1] for k in scores if k[0] == scenario and k[1] != EXPERT})
        for entry in entries:
            seeds = sorted(s for (sc, e, s) in scores if sc == scenario and e == entry)
            pairs = []
            for s in seeds:
                mine, ref = scores[(scenario, entry, s)], scores[(scenario, EXPERT, s)]
                keys = sorted(set(mine) & set(ref))
                pairs.append(np.array([[mine[k], ref[k]] for k in keys]))
            means = np.concatenate(pairs).mean(0)
            boot = []
            for _ in range(2000):
                draw = np.concatenate([p[rng.integers(0, len(p), len(p))] for p in pairs])
                boot.append(draw[:, 0].mean() / draw[:, 1].mean())
            low, high = np.percentile(boot, [2.5, 97.5])
            share = means[0] / means[1]
            print(
                f"| {scenario} | {entry} | {means[0]:.1f} | {means[1]:.1f} | {share:.2f} "
                f"[{low:.2f}, {high:.2f}] | {'yes' if share >= TARGET else 'no'} |"
            )


if __name__ == "__main__":
    main()
