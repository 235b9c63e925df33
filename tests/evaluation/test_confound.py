"""The data check (``unrest info --confound``): residuals cross-fitted by episode, the action-
return link on synthetic data whose answer is set by construction, and the toy junction."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from unrest.cli import app
from unrest.config import ConfigError
from unrest.config.confound import ConfoundConfig
from unrest.data.collect import collect_episodes
from unrest.data.episode import ActionSpec, Episode, EpisodeDataset, action_spec_from_space
from unrest.data.io import save_dataset
from unrest.envs.toy_driving import OBS_DIM, ToyDrivingEnv, make_expert
from unrest.evaluation.confound import (
    CONFOUND_LINK,
    confound_check,
    confound_table,
    contexts,
    cross_fitted_residuals,
    episode_folds,
    errors_given_return,
    hidden_draws,
    other_fold_neighbours,
)
from unrest.files import finite_or_none

TRAIT = 0.3  # how much a hidden per-episode trait moves the action (synthetic data)
ACTION_NOISE = 0.1  # the action's own per-step noise: what no return can explain


STEPS, HORIZON = 40, 10  # the synthetic episodes' length and the check's h


def synthetic(linked: bool, episodes: int = 300, seed: int = 0) -> EpisodeDataset:
    """Actions = a function of the state + TRAIT x a hidden per-episode trait b + noise. The
    rewards follow the state and, when ``linked``, b too (a bold driver's returns); else an
    independent draw c of the same size: then the return says nothing about the action given
    the state. The state holds the time (column 2), so a return's residual w_t x b (w_t: the
    steps it sums) reveals b, and the return explains TRAIT^2 / (TRAIT^2 + noise^2) of the
    action's residual (``expected_link``)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(episodes):
        b, c = rng.normal(), rng.normal()
        obs = rng.normal(size=(STEPS + 1, 3)).astype(np.float32)
        obs[:, 2] = np.arange(STEPS + 1) / STEPS
        steps = STEPS
        action = np.tanh(0.5 * obs[:-1, 0]) + TRAIT * b + ACTION_NOISE * rng.normal(size=steps)
        reward = 0.1 * obs[:-1, 1] + (b if linked else c)
        out.append(
            Episode(
                observations=obs,
                actions=np.clip(action, -2.5, 2.5).astype(np.float32)[:, None],
                rewards=reward.astype(np.float32),
                terminations=np.eye(steps, dtype=bool)[-1],
                truncations=np.zeros(steps, dtype=bool),
                infos={"trait": np.full(steps, b), "t": np.arange(steps)},
            )
        )
    spec = ActionSpec(kind="box", dim=1, low=(-2.5,), high=(2.5,))
    return EpisodeDataset(tuple(out), obs_dim=3, action_spec=spec, name="synthetic")


def expected_link(kind: str) -> tuple[float, float]:
    """(explained share, linear correlation) of the linked synthetic data: the correlation of
    w_t b with b pooled over t is E[w] / sqrt(E[w^2]), times the action's own share."""
    own = TRAIT**2 / (TRAIT**2 + ACTION_NOISE**2)
    to_end = STEPS - np.arange(STEPS, dtype=np.float64)
    w = to_end if kind == "return_to_go" else np.minimum(to_end, HORIZON)
    return own, float(w.mean() / np.sqrt((w**2).mean()) * np.sqrt(own))


def toy_with_cross_types(episodes: int) -> EpisodeDataset:
    """The toy junction's mixed expert, with the cross vehicle's hidden type kept per step."""
    eps = collect_episodes(
        ToyDrivingEnv,
        functools.partial(make_expert),
        episodes,
        0,
        info_keys=("revealed", "cross_aggressive"),
        progress=False,
    )
    return EpisodeDataset(
        tuple(eps),
        obs_dim=OBS_DIM,
        action_spec=action_spec_from_space(ToyDrivingEnv().action_space),
        name="toy",
        env_id="unrest/ToyDriving-v0",
    )


@pytest.fixture(scope="module")
def toy() -> EpisodeDataset:
    return toy_with_cross_types(240)


def test_folds_split_episodes_never_their_steps() -> None:
    episode_id = np.repeat(np.arange(23), np.arange(1, 24))
    fold = episode_folds(episode_id, 5, seed=3)
    for e in range(23):
        assert np.unique(fold[episode_id == e]).size == 1
    per_fold = np.bincount([fold[episode_id == e][0] for e in range(23)])
    assert per_fold.max() - per_fold.min() <= 1  # episodes dealt round-robin


def test_residuals_match_a_loop_that_reads_only_other_folds() -> None:
    rng = np.random.default_rng(0)
    states = rng.normal(size=(150, 2)).astype(np.float32)
    targets = rng.normal(size=(150, 2))
    fold = episode_folds(np.repeat(np.arange(15), 10), 3, seed=0)
    fast = cross_fitted_residuals(states, targets, fold, neighbours=4)
    for i in range(150):
        d = ((states - states[i]) ** 2).sum(axis=1).astype(np.float64)
        d[fold == fold[i]] = np.inf
        nearest = np.argsort(d, kind="stable")[:4]
        np.testing.assert_allclose(fast[i], targets[i] - targets[nearest].mean(axis=0), atol=1e-9)


def test_the_fit_given_the_return_matches_a_loop() -> None:
    rng = np.random.default_rng(4)
    states = rng.normal(size=(90, 2)).astype(np.float32)
    actions, returns = rng.normal(size=(90, 2)), rng.normal(size=90)
    fold = episode_folds(np.repeat(np.arange(9), 10), 3, seed=1)
    pool = other_fold_neighbours(states, fold, 15)
    given_return, given_state = errors_given_return(actions, returns, pool, 3)
    for i in range(90):
        others = np.flatnonzero(fold != fold[i])
        d = ((states[others] - states[i]) ** 2).sum(axis=1)
        near = others[np.argsort(d, kind="stable")[:15]]
        closest = near[np.argsort(np.abs(returns[near] - returns[i]), kind="stable")[:3]]
        np.testing.assert_allclose(given_return[i], (actions[i] - actions[closest].mean(0)) ** 2)
        np.testing.assert_allclose(given_state[i], (actions[i] - actions[near].mean(0)) ** 2)


def test_an_episodes_own_steps_never_predict_its_residual() -> None:
    """Each episode's states sit in a tight cluster of their own and share one target: read
    by its own steps the target would be predicted exactly and the residual vanish."""
    rng = np.random.default_rng(1)
    centres, values = rng.normal(size=(40, 2)) * 10, rng.normal(size=40)
    episode_id = np.repeat(np.arange(40), 25)
    states = (centres[episode_id] + 0.01 * rng.normal(size=(1000, 2))).astype(np.float32)
    targets = values[episode_id][:, None]
    residual = cross_fitted_residuals(states, targets, episode_folds(episode_id, 5, 0), 5)
    assert residual.var() > 0.5 * targets.var()


def _link(report: dict, context: str = "all", kind: str = "return_to_go") -> dict:
    links = report["contexts"][context]["links"]
    return links["speed_cmd" if "speed_cmd" in links else "action_0"][kind]


def test_independent_actions_and_returns_show_no_link() -> None:
    report = confound_check(synthetic(linked=False), ConfoundConfig.of(horizon=HORIZON))
    for kind in ("return_to_go", "h_step"):
        numbers = _link(report, kind=kind)
        assert abs(numbers["correlation"]) < 0.1
        assert numbers["link"] < 0.15 < CONFOUND_LINK
    assert report["links_above_threshold"] == []


@pytest.mark.parametrize("kind", ["return_to_go", "h_step"])
def test_linked_actions_and_returns_show_the_link_they_were_built_with(kind: str) -> None:
    report = confound_check(synthetic(linked=True), ConfoundConfig.of(horizon=HORIZON))
    share, correlation = expected_link(kind)  # 0.9; 0.82 and 0.92
    numbers = _link(report, kind=kind)
    assert numbers["correlation"] == pytest.approx(correlation, abs=0.05)
    # The kNN reads a little below the share it was built with: its neighbourhoods blur both
    # the state and the return (0.79 here against 0.9).
    assert share - 0.15 <= numbers["explained_share"] <= share + 0.02
    assert numbers["high_return_shift"] > 1.0  # the best returns ask for a bolder action
    assert {a["context"] for a in report["links_above_threshold"]} == {"all"}
    assert report["hidden_draws"]["trait"]["correlation_with_return"] > 0.9


def test_the_toy_junction_shows_its_link_and_its_hidden_draw(toy: EpisodeDataset) -> None:
    report = confound_check(toy)
    approach = _link(report, "junction_approach")
    # At the junction the gamble's outcome is the return's residual: it says much about
    # the action there, though its linear correlation is negative (the crashes dominate).
    assert approach["link"] >= CONFOUND_LINK
    assert approach["correlation"] < 0
    control = confound_check(synthetic(linked=False), ConfoundConfig.of(horizon=HORIZON))
    assert approach["link"] > 2 * _link(control)["link"]
    above = {(a["context"], a["return"]) for a in report["links_above_threshold"]}
    assert {("junction_approach", "return_to_go"), ("free_road", "h_step")} <= above
    assert report["hidden_draws"]["cross_aggressive"]["correlation_with_return"] < -0.2
    assert "revealed" not in report["hidden_draws"]  # it changes within an episode


def test_hidden_draws_keep_only_what_is_constant_within_each_episode() -> None:
    draws = hidden_draws(synthetic(linked=True, episodes=30))
    assert sorted(draws) == ["trait"]
    assert draws["trait"]["episodes"] == 30


def test_toy_contexts_name_the_decision_window_and_the_free_road(toy: EpisodeDataset) -> None:
    masks = contexts(toy)
    assert list(masks) == ["all", "junction_approach", "free_road"]
    raw = np.concatenate([ep.states for ep in toy.episodes])
    assert not (masks["junction_approach"] & masks["free_road"]).any()
    assert (raw[masks["free_road"], 2] == 0).all()  # no cross vehicle in view
    assert (raw[masks["junction_approach"], 5] == 0).all()  # its type not shown yet
    assert list(contexts(synthetic(linked=False, episodes=3))) == ["all"]


def test_town_contexts_read_the_stop_lines_and_the_leader() -> None:
    pytest.importorskip("libsumo")
    from unrest.evaluation.confound import CONTEXTS

    rows = np.full((4, 37), 50.0, dtype=np.float32)
    rows[0, 13] = 10.0  # a red light 10 m ahead
    rows[1, 14] = 20.0  # a stop sign 20 m ahead
    rows[2, 1] = 5.0  # a leader 5 m ahead: not free road, no line either
    masks = CONTEXTS["unrest/Town-v0"](rows)
    assert masks["light"].tolist() == [True, False, False, False]
    assert masks["stop"].tolist() == [False, True, False, False]
    assert masks["free_road"].tolist() == [False, False, False, True]
    extended = np.concatenate([rows, np.full((4, 11), 50.0, dtype=np.float32)], axis=1)
    extended[:, 38:42] = extended[:, 44:47] = 0.0
    extended[3, 42] = 15.0  # a yield line 15 m ahead
    masks = CONTEXTS["unrest/Town-v0"](extended)
    assert masks["junction_approach"].tolist() == [True, True, False, True]
    assert not masks["free_road"].any()


def test_the_report_is_json_and_reads_back_the_same() -> None:
    report = confound_check(synthetic(linked=True, episodes=20), ConfoundConfig.of(folds=4))
    text = json.dumps(finite_or_none(report), allow_nan=False)
    assert json.loads(text) == finite_or_none(report)
    assert report["settings"]["folds"] == 4
    assert "links >= 0.3: all/action_0/return_to_go" in confound_table(report)


def test_more_folds_than_episodes_are_refused() -> None:
    with pytest.raises(ConfigError, match="folds"):
        confound_check(synthetic(linked=False, episodes=3), ConfoundConfig.of(folds=4))


def test_max_steps_reads_whole_episodes() -> None:
    report = confound_check(synthetic(linked=False, episodes=60), ConfoundConfig.of(max_steps=400))
    assert report["dataset_steps"] == 60 * STEPS
    assert report["steps"] % STEPS == 0 and 400 <= report["steps"] <= 400 + STEPS


runner = CliRunner()


def test_info_confound_prints_a_table_and_writes_its_json(tmp_path: Path) -> None:
    data = save_dataset(toy_with_cross_types(30), tmp_path / "toy.npz")
    out = tmp_path / "check.json"
    result = runner.invoke(
        app, ["info", "--data", str(data), "--confound", "--horizon", "20", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "junction_approach" in result.output and "hidden draws" in result.output
    written = json.loads(out.read_text())
    assert written["settings"]["horizon"] == 20
    result = runner.invoke(app, ["info", "--data", str(data), "--confound", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["contexts"].keys() == written["contexts"].keys()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--json"], "--json and --out go with --confound"),
        (["--confound", "--folds", "1"], "--folds"),
        (["--confound", "--folds", "31"], "31 folds need at least as many episodes"),
        (["--confound", "--top-share", "0.9"], "--top-share"),
    ],
)
def test_info_confound_refuses_bad_input_in_one_line(
    tmp_path: Path, args: list[str], message: str
) -> None:
    data = save_dataset(synthetic(linked=False, episodes=30), tmp_path / "s.npz")
    result = runner.invoke(app, ["info", "--data", str(data), *args])
    assert result.exit_code == 2
    assert message in result.output
    assert result.output.count("\n") == 1 and result.output.startswith("error:")
