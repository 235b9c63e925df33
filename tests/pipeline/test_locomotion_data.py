"""unrest make-dataset (unrest.pipeline.locomotion_data, unrest.pipeline.sac): D4RL's medium,
medium-replay and medium-expert datasets at small sizes (a few hundred SAC steps), on Hopper
and on a stochastic env: read back through Minari's API and unrest's loader, their counts, the
replay buffer, the summary, the kept policies, and the refusals.

Skipped, saying why, where the ``mujoco`` or ``sac`` extra is missing."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import minari
import numpy as np
import pytest
from typer.testing import CliRunner

from tests.envs.test_mujoco import needs_mujoco
from unrest.cli import app
from unrest.config import ConfigError
from unrest.config.locomotion_data import LocomotionDataConfig
from unrest.data.io import load_dataset
from unrest.envs.locomotion import REF_MAX_SCORE, REF_MIN_SCORE
from unrest.pipeline import sac
from unrest.pipeline.locomotion_data import SUMMARY, make_dataset

pytestmark = [
    needs_mujoco,
    pytest.mark.skipif(
        importlib.util.find_spec("stable_baselines3") is None,
        reason="stable-baselines3 is not installed: make-dataset needs the `sac` extra "
        "(pip install 'unrest[sac]', or the lock's pins)",
    ),
]

SMALL = LocomotionDataConfig.of(
    sac_steps=200,
    learning_starts=100,
    eval_every=100,
    eval_episodes=1,
    expert_steps=150,
    transitions=300,
)
SMALL_FLAGS = ["--sac-steps", "200", "--learning-starts", "100", "--eval-every", "100",
               "--eval-episodes", "1", "--expert-steps", "150", "--transitions", "300"]  # fmt: skip
HOPPER = "unrest/Hopper-v5"


def equal_episodes(a: Any, b: Any) -> bool:
    keys = ("observations", "actions", "rewards", "terminations", "truncations")
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in keys)


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("minari")


@pytest.fixture(scope="module")
def hopper(minari_root: Path) -> dict[str, Path]:
    """The three Hopper datasets of seed 0 under a Minari root, sharing kept policies."""
    policies = minari_root.parent / "policies"
    return {
        kind: make_dataset(
            HOPPER,
            kind,
            minari_root / "unrest" / f"hopper-{kind}-v0",
            seed=0,
            settings=SMALL,
            policies=policies,
            progress=False,
        )
        for kind in ("medium-replay", "medium", "medium-expert")
    }


def summary_of(path: Path) -> dict[str, Any]:
    return json.loads((path / SUMMARY).read_text())


def test_medium_reads_back_through_minari_and_unrest(
    hopper: dict[str, Path], minari_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    opened = minari.load_dataset("unrest/hopper-medium-v0")
    assert opened.total_steps == SMALL.transitions
    assert opened.spec.env_spec is not None and opened.spec.env_spec.id == HOPPER
    env = opened.recover_environment()
    assert env.observation_space == opened.observation_space
    env.close()
    ours = load_dataset(hopper["medium"])
    assert ours.env_id == HOPPER and len(ours) == SMALL.transitions
    assert ours.n_episodes == opened.total_episodes
    assert ours.collection["kind"] == "medium" and ours.collection["transitions"] == 300
    first = next(opened.iterate_episodes())
    assert np.array_equal(first.actions, ours.episodes[0].actions)
    # Every episode ends terminated (Hopper fell) or truncated (time limit, or the cut).
    assert all(ep.terminations[-1] != ep.truncations[-1] for ep in ours.episodes)


def test_medium_replay_is_the_training_s_replay_buffer(hopper: dict[str, Path]) -> None:
    replay = load_dataset(hopper["medium-replay"])
    assert len(replay) == SMALL.sac_steps  # no early stop at this size: every step trained
    assert summary_of(hopper["medium-replay"])["policies"]["medium"]["steps"] == SMALL.sac_steps


def test_replay_episodes_are_the_buffer_in_order() -> None:
    training = sac.train_sac(HOPPER, 3, 150, learning_starts=100, eval_every=150,
                             eval_episodes=1, eval_seed=0, progress=False)  # fmt: skip
    episodes = sac.replay_episodes(training.model)
    buffer = training.model.replay_buffer
    actions = np.concatenate([ep.actions for ep in episodes])
    # Full, exactly: the buffer is as large as the training. No episode under 2 steps here.
    assert buffer.full and len(actions) == buffer.buffer_size == 150
    assert np.array_equal(actions, buffer.actions[:150, 0])  # Hopper's bounds: [-1, 1]
    for ep in episodes:
        assert bool(ep.terminations[-1]) != bool(ep.truncations[-1])
    first = len(episodes[0])  # its observations: the buffer's, the last one its next_obs
    stored = buffer.observations[:first, 0].astype(np.float32)  # MuJoCo's float64 obs
    assert np.array_equal(episodes[0].observations[:-1], stored)
    assert np.array_equal(
        episodes[0].observations[-1], buffer.next_observations[first - 1, 0].astype(np.float32)
    )
    assert episodes[-1].truncations[-1]  # the episode the training stopped in


def test_medium_expert_is_medium_then_an_expert_s_rollouts(hopper: dict[str, Path]) -> None:
    medium = load_dataset(hopper["medium"])
    mixed = load_dataset(hopper["medium-expert"])
    summary = summary_of(hopper["medium-expert"])
    n_medium = summary["parts"]["medium"]["n_episodes"]
    assert n_medium == medium.n_episodes
    assert all(map(equal_episodes, mixed.episodes[:n_medium], medium.episodes))
    assert len(mixed) == 2 * SMALL.transitions
    assert summary["parts"]["expert"]["n_transitions"] == SMALL.transitions
    assert summary["policies"]["expert"]["steps"] == SMALL.expert_steps


def test_the_summary_records_sizes_scores_references_and_shortfalls(
    hopper: dict[str, Path],
) -> None:
    summary = summary_of(hopper["medium-expert"])
    dataset = summary["dataset"]
    assert dataset["n_transitions"] == 600 and dataset["kind"] == "medium-expert"
    assert dataset["d4rl_counterpart"] == "hopper-medium-expert-v2"
    assert set(dataset["return"]) == {"mean", "std", "min", "max"}
    assert dataset["normalized_score"]["mean"] == pytest.approx(
        100
        * (dataset["return"]["mean"] - REF_MIN_SCORE["hopper"])
        / (REF_MAX_SCORE["hopper"] - REF_MIN_SCORE["hopper"])
    )
    references = summary["reference_returns"]
    assert (references["random"], references["expert"]) == (-20.272305, 3234.3)
    assert "d4rl/infos.py" in references["source"] and "v2" in references["source"]
    assert "v5" in summary["env_version"] and "v2" in summary["env_version"]
    assert summary["recipe"]["settings"] == SMALL.to_json()
    shortfalls = " ".join(summary["recipe"]["smaller_than_recipe"])
    assert "300 transitions" in shortfalls and "did not reach the target" in shortfalls
    medium = summary["policies"]["medium"]
    assert [e["step"] for e in medium["evaluations"]] == [100, 200]
    assert medium["target_reached"] is False and medium["steps_per_second"] > 0


def test_kept_policies_are_reused_and_other_settings_refused(
    hopper: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_training(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("trained again")

    monkeypatch.setattr(sac, "train_sac", no_training)
    policies = hopper["medium"].parent.parent.parent / "policies"
    again = make_dataset(HOPPER, "medium-expert", tmp_path / "again", settings=SMALL,
                         policies=policies, progress=False)  # fmt: skip
    assert all(map(equal_episodes, load_dataset(again).episodes,
                   load_dataset(hopper["medium-expert"]).episodes))  # fmt: skip
    replay = make_dataset(HOPPER, "medium-replay", tmp_path / "replay", settings=SMALL,
                          policies=policies, progress=False)  # fmt: skip
    assert all(map(equal_episodes, load_dataset(replay).episodes,
                   load_dataset(hopper["medium-replay"]).episodes))  # fmt: skip
    other = LocomotionDataConfig.of(**{**SMALL.to_json(), "target_score": 50.0})
    with pytest.raises(ConfigError, match="medium policy was trained with"):
        make_dataset(HOPPER, "medium", tmp_path / "other", settings=other, policies=policies)
    assert not (tmp_path / "other").exists()


def test_the_stochastic_env_s_medium_dataset(tmp_path: Path) -> None:
    env_id = "unrest/HopperStochastic-v5"
    settings = LocomotionDataConfig.of(**{**SMALL.to_json(), "sac_steps": 120})
    out = make_dataset(env_id, "medium", tmp_path / "stochastic", seed=1, settings=settings,
                       progress=False)  # fmt: skip
    opened = minari.MinariDataset(out / "data")
    assert opened.spec.env_spec is not None and opened.spec.env_spec.id == env_id
    assert opened.total_steps == SMALL.transitions
    summary = summary_of(out)
    assert summary["dataset"]["env_id"] == env_id
    assert summary["dataset"]["d4rl_counterpart"] == "hopper-medium-v2"
    assert summary["policies"]["medium"]["steps"] == 120


def test_rollout_cuts_the_last_episode_at_the_count(hopper: dict[str, Path]) -> None:
    episodes = load_dataset(hopper["medium"]).episodes
    assert episodes[-1].truncations[-1] and not episodes[-1].terminations[-1]


runner = CliRunner()


def invoke(*args: str | Path) -> tuple[int, str]:
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


def test_the_command_makes_a_dataset_with_a_progress_bar(tmp_path: Path) -> None:
    code, output = invoke("make-dataset", "--env", HOPPER, "--kind", "medium-replay", "--out",
                          tmp_path / "replay", *SMALL_FLAGS)  # fmt: skip
    assert code == 0, output
    assert f"wrote {tmp_path / 'replay'}" in output
    assert "SAC medium" in output  # the training's bar (CliRunner merges stderr)
    assert len(load_dataset(tmp_path / "replay")) == SMALL.sac_steps


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--kind", "expert"], "--kind 'expert': expected one of medium, medium-replay"),
        (["--env", "unrest/ToyDriving-v0"], "make-dataset makes the locomotion envs' datasets"),
        (["--out", "{tmp}/data.npz"], "make-dataset writes a Minari dataset"),
        (["--out", "{tmp}"], "exists (a directory); make-dataset writes a new dataset"),
        (["--transitions", "0"], "--transitions"),
        (["--target-score", "0"], "target_score"),
        (["--policies", "{tmp}/file"], "exists and is not a directory"),
    ],
    ids=["kind", "env", "npz", "existing out", "transitions", "target", "policies file"],
)
def test_bad_input_is_one_error_line_and_nothing_written(
    tmp_path: Path, flags: list[str], message: str
) -> None:
    (tmp_path / "file").write_text("")
    given = {"--env": HOPPER, "--kind": "medium", "--out": str(tmp_path / "new")}
    for flag, value in zip(flags[::2], flags[1::2], strict=True):
        given[flag] = value.format(tmp=tmp_path)
    code, output = invoke("make-dataset", *[x for kv in given.items() for x in kv])
    assert code == 2, output
    lines = output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_help_explains_every_flag() -> None:
    code, output = invoke("make-dataset", "--help")
    assert code == 0
    flags = ["--env", "--kind", "--out", "--seed", "--sac-steps", "--target-score",
             "--eval-every", "--eval-episodes", "--expert-steps", "--transitions",
             "--learning-starts", "--policies", "--quiet"]  # fmt: skip
    assert all(flag in output for flag in flags)
    assert "D4RL" in output and "medium-replay" in output


def test_training_stops_at_the_first_evaluation_that_reaches_the_target(tmp_path: Path) -> None:
    # A random policy's normalized score on Hopper is about 1: a target of 0.5 is reached at
    # the first evaluation, and the buffer holds the steps up to it.
    settings = LocomotionDataConfig.of(**{**SMALL.to_json(), "sac_steps": 400, "target_score": 0.5})
    out = make_dataset(HOPPER, "medium-replay", tmp_path / "early", settings=settings,
                       progress=False)  # fmt: skip
    medium = summary_of(out)["policies"]["medium"]
    assert medium["target_reached"] is True and medium["steps"] == SMALL.eval_every
    assert [e["step"] for e in medium["evaluations"]] == [SMALL.eval_every]
    # Every step up to it, but for an episode the stop left 1 step long (the loaders skip
    # those; here the last one is).
    assert SMALL.eval_every - 1 <= len(load_dataset(out)) <= SMALL.eval_every
    assert not any("target" in s for s in summary_of(out)["recipe"]["smaller_than_recipe"])
