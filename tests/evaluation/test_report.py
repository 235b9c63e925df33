"""The paper's figures (unrest.evaluation.report): each writes a PNG and returns what it drew."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from tests.conftest import BOX_SPEC, random_dataset
from unrest.config import resolve_fit_config
from unrest.data.episode import EpisodeDataset
from unrest.data.io import save_dataset
from unrest.evaluation import report
from unrest.files import read_json
from unrest.methods import load_planner
from unrest.pipeline.fit import fit
from unrest.runs import load_npz

PNG = b"\x89PNG\r\n\x1a\n"
LENGTHS = [30, 45, 20, 60, 38, 25]
FAKE_ID = "unrest_test/FakeRender-v0"


def is_png(path: Path) -> bool:
    return path.is_file() and path.stat().st_size > 1000 and path.read_bytes()[:8] == PNG


class FakeRenderEnv(gym.Env[np.ndarray, np.ndarray]):
    """A Box-observation env matching the fixture run (obs 3, actions in BOX_SPEC) whose
    ``rgb_array`` frame shows the timestep as a bar; ``length`` steps per episode."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012 (gym API)

    def __init__(self, render_mode: str | None = None, length: int = 24) -> None:
        self.render_mode, self.length, self.t = render_mode, length, 0
        self.observation_space = gym.spaces.Box(-20.0, 20.0, (3,), np.float32)
        self.action_space = gym.spaces.Box(
            np.asarray(BOX_SPEC.low, np.float32), np.asarray(BOX_SPEC.high, np.float32)
        )

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def _obs(self) -> np.ndarray:
        return (self.np_random.normal(size=3) * 2.0 + 1.0).astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.t += 1
        done = self.t >= self.length
        info = {"success": True, "route_completion": 100.0} if done else {}
        return self._obs(), float(self.np_random.normal()), done, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        frame = np.zeros((48, 64, 3), np.uint8)
        frame[:, : 2 * self.t + 1] = (200, 60, 60)
        return frame


if FAKE_ID not in gym.registry:
    gym.register(id=FAKE_ID, entry_point=FakeRenderEnv)


@pytest.fixture(scope="module")
def dataset() -> EpisodeDataset:
    return random_dataset(0, LENGTHS, obs_dim=3, spec=BOX_SPEC, name="box")


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory, dataset: EpisodeDataset) -> Path:
    """A results directory: ``data/box.npz`` and one fitted tiny UNREST run ``runs/unrest``."""
    root = tmp_path_factory.mktemp("results")
    config = resolve_fit_config(
        "tiny",
        assignments=[
            "returns.train.steps=20",
            "policy.train.steps=20",
            "truncated.train.steps=20",
            "segmentation.eps_quantile=0.9",
            "segmentation.horizon=10",
            "segmentation.min_uncertain=3",
        ],
        device="cpu",
    )
    fit(config, dataset, root / "runs" / "unrest", progress=False)
    save_dataset(dataset, root / "data" / "box.npz")
    return root


@pytest.fixture(scope="module")
def run_dir(results: Path) -> Path:
    return results / "runs" / "unrest"


def labels_and_eps(run_dir: Path) -> tuple[dict[str, np.ndarray], float]:
    labels = load_npz(run_dir / "uncertainty" / "labels.npz")
    return labels, float(read_json(run_dir / "uncertainty" / "done.json")["eps"])


# ---------------------------------------------------------------------------------------------


def test_u_distribution_share_above_eps(run_dir: Path, tmp_path: Path) -> None:
    labels, eps = labels_and_eps(run_dir)
    out = report.u_distribution_figure(run_dir, tmp_path / "u.png")
    assert is_png(tmp_path / "u.png")
    assert out["eps"] == eps
    assert out["share_above"] == pytest.approx(float(np.mean(labels["u"] > eps)))
    done = read_json(run_dir / "uncertainty" / "done.json")
    assert out["share_above"] == pytest.approx(done["share_uncertain_steps"])
    assert sum(out["counts"]) == out["n"] == sum(LENGTHS)


def test_u_distribution_linear_axis_and_zeros(tmp_path: Path) -> None:
    u = np.array([0.0, 0.0, 0.5, 1.0, 2.0, 3.0])
    out = report.plot_u_distribution(u, 1.5, tmp_path / "u.png", bins=5, log_x=False)
    assert is_png(tmp_path / "u.png")
    assert out["share_above"] == pytest.approx(2 / 6)
    assert sum(out["counts"]) == 6
    # On a log axis, exact zeros fall into the first bin rather than out of the histogram.
    out = report.plot_u_distribution(u, 1.5, tmp_path / "ulog.png", bins=5, log_x=True)
    assert sum(out["counts"]) == 6 and out["counts"][0] >= 2


def test_label_episodes_draws_the_highest_peaks(run_dir: Path, tmp_path: Path) -> None:
    labels, eps = labels_and_eps(run_dir)
    out = report.plot_label_episodes(labels, eps, tmp_path / "ep.png", n_episodes=2)
    assert is_png(tmp_path / "ep.png")
    peaks = [labels["u"][labels["episode_id"] == e].max() for e in range(len(LENGTHS))]
    assert [d["episode"] for d in out["episodes"]] == list(np.argsort(peaks)[::-1][:2])
    assert [d["length"] for d in out["episodes"]] == [
        LENGTHS[d["episode"]] for d in out["episodes"]
    ]


# ---------------------------------------------------------------------------------------------
# Rollouts with frames


def test_choose_frame_steps_spans_the_uncertain_stretch() -> None:
    u = np.zeros(60)
    uncertain = np.zeros(60, bool)
    uncertain[20:26] = True
    u[20:26] = [1, 2, 5, 3, 2, 1]
    steps = report.choose_frame_steps(uncertain, u, 5)
    assert len(steps) == 5 and steps == sorted(steps)
    assert steps[0] < 20 and steps[-1] > 25
    assert report.choose_frame_steps(np.zeros(7, bool), np.zeros(7), 5) == [0, 2, 3, 4, 6]
    # A short spike of larger u early on does not win over the long stretch.
    uncertain[2] = True
    u[2] = 9.0
    assert report.choose_frame_steps(uncertain, u, 5) == steps


def test_rollouts_with_rendered_frames(run_dir: Path, tmp_path: Path) -> None:
    results = report.plot_uncertainty_rollouts(
        run_dir, FAKE_ID, [0, 1], tmp_path, env_kwargs={"length": 24}, n_frames=4
    )
    assert [r["seed"] for r in results] == [0, 1]
    for r in results:
        assert is_png(Path(r["path"]))
        assert r["length"] == 24
        assert len(r["frame_steps"]) == 4 and all(0 <= s < 24 for s in r["frame_steps"])
        assert r["metrics"]["route_completion"] == 100.0
    # The trace holds one frame per step, of s_t; the planner's flags are its info.
    env = FakeRenderEnv(render_mode="rgb_array", length=12)
    trace = report.rollout_trace(load_planner(run_dir), env, seed=3, frame_size=16)
    assert trace.length == 12 and len(trace.frames) == 12
    assert max(trace.frames[0].shape[:2]) <= 16
    assert trace.frames[5][0, :, 0].tolist() != trace.frames[6][0, :, 0].tolist()
    assert set(np.unique(trace.h)) <= set(range(11))
    assert np.all(trace.h[trace.uncertain] == 0)


def test_rollout_without_frames(run_dir: Path, tmp_path: Path) -> None:
    env = FakeRenderEnv(render_mode=None, length=10)
    trace = report.rollout_trace(load_planner(run_dir), env, seed=0)
    assert trace.frames == []
    out = report.plot_rollout(trace, tmp_path / "r.png", eps=0.1, frame_steps=[1, 5])
    assert is_png(tmp_path / "r.png")
    assert out["frame_steps"] == [] and out["length"] == 10
    assert out["return"] == pytest.approx(float(trace.rewards.sum()))


# ---------------------------------------------------------------------------------------------
# Calibration


def test_calibration_numbers(run_dir: Path, dataset: EpisodeDataset, tmp_path: Path) -> None:
    preds, steps = report.return_predictions(run_dir, dataset, max_steps=None)
    labels, _ = labels_and_eps(run_dir)
    assert steps.tolist() == list(range(sum(LENGTHS)))
    # The mixture is the one the labelling stage computed.
    np.testing.assert_allclose(preds["a"].ensemble_mean, labels["mean_a"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(preds["s"].ensemble_var, labels["var_s"], rtol=1e-4, atol=1e-6)
    out = report.plot_calibration(preds, tmp_path / "cal.png", n_points=50)
    assert is_png(tmp_path / "cal.png")
    for name in ("a", "s"):
        p = preds[name]
        for variant, mean, var in (
            ("ensemble", p.ensemble_mean, p.ensemble_var),
            ("single", p.single_mean, p.single_var),
        ):
            m = out[name][variant]
            assert m["rmse"] == pytest.approx(np.sqrt(np.mean((p.target - mean) ** 2)))
            nll = np.mean(0.5 * np.log(2 * np.pi * var) + (p.target - mean) ** 2 / (2 * var))
            assert m["nll"] == pytest.approx(nll)
            assert np.all(np.diff(m["coverage"]) >= 0)
            assert all(0.0 <= c <= 1.0 for c in m["coverage"])
        assert p.n_members == 5
        # Member 0 is one of the mixture's components, not the mixture.
        assert not np.allclose(p.single_mean, p.ensemble_mean)


def test_calibration_metrics_of_a_calibrated_gaussian() -> None:
    rng = np.random.default_rng(0)
    mu, sd = rng.normal(size=20000), rng.uniform(0.5, 2.0, size=20000)
    y = mu + sd * rng.normal(size=mu.size)
    m = report.calibration_metrics(y, mu, sd**2)
    np.testing.assert_allclose(m["coverage"], m["levels"], atol=0.015)
    assert m["calibration_error"] < 0.01
    assert m["rmse"] == pytest.approx(np.sqrt(np.mean((y - mu) ** 2)))


# ---------------------------------------------------------------------------------------------
# Segment lengths


def test_part_lengths_by_hand() -> None:
    u = np.array([0, 0, 5, 0, 0, 0, 0, 0], float)
    certain, uncertain = report.part_lengths(u, eps=1.0, c=3)
    assert certain.tolist() == [2, 3] and uncertain.tolist() == [3]
    certain, uncertain = report.part_lengths(u, eps=1.0, c=3, horizon=2)
    assert certain.tolist() == [2, 2, 1] and uncertain.tolist() == [3]
    certain, uncertain = report.part_lengths(np.zeros(5), eps=1.0, c=3, horizon=2)
    assert certain.tolist() == [2, 2, 1] and uncertain.tolist() == []


def test_segment_lengths_sum_to_episode_lengths(run_dir: Path, tmp_path: Path) -> None:
    labels, eps = labels_and_eps(run_dir)
    table = report.plot_segment_lengths(
        labels, tmp_path / "seg.png", eps_quantiles=(0.5, 0.9), c_values=(2, 3), horizon=10
    )
    assert is_png(tmp_path / "seg.png")
    assert [(e["c"]) for e in table] == [2, 2, 3, 3]
    for entry in table:
        assert entry["certain"].sum() + entry["uncertain"].sum() == sum(LENGTHS)
        assert entry["certain"].max() <= 10
        assert entry["summary"]["certain"]["count"] == entry["certain"].size
    # At the run's own eps and c, the uncertain steps are the labels' in_uncertain_part.
    entry = report.segment_lengths(labels, [eps], [3])[0]
    assert entry["uncertain"].sum() == int(labels["in_uncertain_part"].sum())
    table = report.segment_lengths_figure(run_dir, tmp_path / "seg_run.png")
    assert is_png(tmp_path / "seg_run.png")
    assert {e["c"] for e in table} == {1, 3, 6}
    assert all(e["certain"].sum() + e["uncertain"].sum() == sum(LENGTHS) for e in table)


# ---------------------------------------------------------------------------------------------
# Sensitivity


SENSITIVITY_ROWS = [
    {"param": "H", "value": v, "metric": "driving_score", "mean": m, "std": s, "n": 3}
    for v, m, s in ((50, 40.0, 3.0), (100, 62.9, 4.0), (1000, 45.0, 5.0))
] + [
    {"param": "eps", "value": v, "metric": "driving_score", "values": vals, "scenario": "new"}
    for v, vals in ((0.5, [30, 34, 32]), (3.0, [60, 64, 62]), (10.0, [41, 40, 42]))
]


def test_sensitivity_from_json_and_csv(tmp_path: Path) -> None:
    path = tmp_path / "sensitivity.json"
    path.write_text(json.dumps({"rows": SENSITIVITY_ROWS}))
    out = report.plot_sensitivity(path, tmp_path / "sens.png")
    assert is_png(tmp_path / "sens.png")
    h = out["driving_score"]["H"]["all"]
    assert h == {"value": [50.0, 100.0, 1000.0], "mean": [40.0, 62.9, 45.0], "std": [3.0, 4.0, 5.0]}
    e = out["driving_score"]["eps"]["new"]
    assert e["mean"] == pytest.approx([32.0, 62.0, 41.0])
    assert e["std"] == pytest.approx(
        [np.std([30, 34, 32]), np.std([60, 64, 62]), np.std([41, 40, 42])]
    )
    csv_path = tmp_path / "sensitivity.csv"
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["param", "value", "metric", "mean", "std"])
        writer.writeheader()
        for r in SENSITIVITY_ROWS[:3]:
            writer.writerow({k: r[k] for k in ("param", "value", "metric", "mean", "std")})
    rows = report.read_sensitivity(csv_path)
    assert [r["mean"] for r in rows] == [40.0, 62.9, 45.0]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"param": "H", "value": 1}]))
    with pytest.raises(ValueError, match="row 0"):
        report.read_sensitivity(bad)


# ---------------------------------------------------------------------------------------------
# build_report


def test_build_report_on_a_run_dir(run_dir: Path) -> None:
    paths = report.build_report(run_dir, env_id=FakeRenderEnv, episode_seeds=(0,))
    names = {p.name for p in paths}
    assert names == {
        "u_distribution.png",
        "uncertainty_dataset_episodes.png",
        "segment_lengths.png",
        "calibration.png",
        "rollout_seed0.png",
    }
    assert all(is_png(p) and p.parent == run_dir / "figures" for p in paths)
    readme = (run_dir / "figures" / "README.md").read_text()
    assert "calibration.png" in readme and "Skipped" not in readme
    numbers = json.loads((run_dir / "figures" / "numbers.json").read_text())
    assert numbers["unrest/calibration"]["n_steps"] == sum(LENGTHS)


def test_build_report_on_a_results_dir(results: Path, tmp_path: Path) -> None:
    root = tmp_path / "res"
    shutil.copytree(results / "runs" / "unrest", root / "runs" / "unrest")
    shutil.copytree(results / "data", root / "data")
    (root / "runs" / "bc").mkdir()
    doc = read_json(results / "runs" / "unrest" / "run.json")
    doc["config"]["method"] = "bc"
    (root / "runs" / "bc" / "run.json").write_text(json.dumps(doc))
    (root / "sensitivity.json").write_text(json.dumps(SENSITIVITY_ROWS))
    paths = report.build_report(root, rollouts=True)
    names = {p.name for p in paths}
    assert {"unrest_u_distribution.png", "unrest_calibration.png", "sensitivity.png"} <= names
    assert not any("rollout" in n for n in names)  # no env id is known for a "box" dataset
    readme = (root / "figures" / "README.md").read_text()
    assert "bc: a bc run" in readme
    assert "no env id known" in readme
    # --runs keeps the figures to the matching runs.
    only_bc = report.build_report(root, rollouts=False, runs="bc*")
    assert not any("unrest_" in p.name for p in only_bc)
    assert "unrest: " not in (root / "figures" / "README.md").read_text()
    # Nothing to find: every figure skipped with a note, no crash.
    empty = tmp_path / "empty"
    empty.mkdir()
    assert report.build_report(empty) == []
    notes = (empty / "figures" / "README.md").read_text()
    assert "no fitted run" in notes and "sensitivity.png: skipped" in notes
