"""``benchmarks/gpu.py --smoke``: the GPU benchmark's code path on the CPU at tiny sizes, so that
the script is known to run before a GPU is lent for it."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import unrest

SRC = Path(unrest.__file__).resolve().parents[1]
SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu.py"

FIGURES = {
    "labelling_labels_per_s",
    "ensemble_train_steps_per_s",
    "policy_train_steps_per_s",
    "unrest_train_iterations_per_s",
    "planner_step_p50_ms",
    "planner_step_p99_ms",
    "planner_step_mean_ms",
    "fit_peak_memory_mb",
    "labelling_peak_memory_mb",
    "planner_peak_memory_mb",
}
# Table 4 has training time per iteration and inference time per step, nothing else.
WITH_PAPER = {
    "policy_train_steps_per_s",
    "unrest_train_iterations_per_s",
    "planner_step_p50_ms",
    "planner_step_p99_ms",
    "planner_step_mean_ms",
}


def test_smoke_run_writes_every_figure_beside_the_paper(tmp_path: Path) -> None:
    out = tmp_path / "gpu.json"
    subprocess.run(
        [sys.executable, str(SCRIPT), "--smoke", "--out", str(out)],
        check=True,
        capture_output=True,
        env={**os.environ, "PYTHONPATH": str(SRC), "UNREST_THREADS": "1", "OMP_NUM_THREADS": "1"},
        timeout=300,
    )
    doc = json.loads(out.read_text())
    assert doc["smoke"] is True and doc["device"] == "cpu"
    assert doc["torch"] and doc["provenance"]["unrest"] == unrest.__version__
    figures = doc["figures"]
    assert set(figures) == FIGURES
    for name, fig in figures.items():
        assert math.isfinite(fig["value"]) and fig["value"] > 0, (name, fig)
        assert "paper" in fig, name
        if name in WITH_PAPER:
            assert math.isfinite(fig["paper"]["value"]) and fig["paper"]["value"] > 0, name
        else:
            assert fig["paper"] is None, name
