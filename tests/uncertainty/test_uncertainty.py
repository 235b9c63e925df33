"""u_t labelling against a per-timestep loop, thresholds, and the test-time predictors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from unrest.config import GPTConfig
from unrest.data.episode import EpisodeDataset
from unrest.data.windows import PackedDataset, pack
from unrest.engine.checkpoint import CheckpointError
from unrest.files import atomic_write_json
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer, mixture_moments
from unrest.uncertainty.estimate import label_uncertainty, resolve_threshold
from unrest.uncertainty.kl import kl_divergence
from unrest.uncertainty.predictors import (
    HeuristicPredictor,
    KNNPredictor,
    NetworkPredictor,
    load_predictor,
)


def return_models(
    obs_dim: int,
    act_dim: int,
    context: int,
    dropout: float = 0.0,
    seed: int = 0,
    n_layer: int = 2,
    position_encoding: str = "learned",
) -> tuple[ReturnTransformer, ReturnTransformer]:
    gpt = GPTConfig(
        n_layer=n_layer,
        n_head=2,
        n_embd=16,
        dropout=dropout,
        position_encoding=position_encoding,  # type: ignore[arg-type]
    )
    torch.manual_seed(seed)
    models = []
    for read_at in ("before_state", "state"):
        model = ReturnTransformer(
            ReturnModelSpec(
                obs_dim=obs_dim,
                act_dim=act_dim,
                context=context,
                read_at=read_at,  # type: ignore[arg-type]
                n_members=3,
                gpt=gpt,
                target_mean=0.5,
                target_std=1.7,
            )
        )
        with torch.no_grad():  # spread the members so the KL is not tiny
            for p in model.parameters():
                p.add_(torch.randn_like(p) * 0.3)
        models.append(model)
    return models[0], models[1]


def reference_labels(
    model_a: ReturnTransformer,
    model_s: ReturnTransformer,
    packed: PackedDataset,
    context: int,
    kl: str = "correct",
) -> dict[str, np.ndarray]:
    """The authors' way: every timestep on its own, batch size 1, read at the last position."""
    out: dict[str, list[float]] = {k: [] for k in ("u", "mean_a", "var_a", "mean_s", "var_s")}
    model_a.eval()
    model_s.eval()
    with torch.no_grad():
        for t in range(packed.n_steps):
            start = max(int(packed.episode_start[t]), t - context + 1)
            states = torch.from_numpy(packed.states[start : t + 1])[None]
            actions = torch.from_numpy(packed.actions[start : t + 1])[None]
            moments = []
            for model in (model_a, model_s):
                mean, var = model.predict(states, actions)  # [K, 1, L]
                moments.append(mixture_moments(mean[:, 0, -1], var[:, 0, -1]))
            (ma, va), (ms, vs) = moments
            u = kl_divergence(kl, ms.double(), vs.double(), ma.double(), va.double())  # type: ignore[arg-type]
            for key, value in (
                ("u", u),
                ("mean_a", ma),
                ("var_a", va),
                ("mean_s", ms),
                ("var_s", vs),
            ):
                out[key].append(float(value))
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("kl", ["correct", "authors"])
@pytest.mark.parametrize("context", [1, 4])
def test_batched_labels_equal_a_per_timestep_loop(
    box_dataset: EpisodeDataset, kl: str, context: int
) -> None:
    packed = pack(box_dataset)
    model_a, model_s = return_models(3, 2, context=4)
    got = label_uncertainty(model_a, model_s, packed, context=context, kl=kl, batch_size=5)  # type: ignore[arg-type]
    ref = reference_labels(model_a, model_s, packed, context, kl)
    for key, value in ref.items():
        assert getattr(got, key).shape == (packed.n_steps,)
        np.testing.assert_allclose(getattr(got, key), value, atol=1e-5, rtol=1e-5, err_msg=key)
    if kl == "correct":
        assert np.max(np.abs(got.u - ref["u"])) < 1e-5
    else:  # the authors' form squares the variances and amplifies float32 rounding
        assert np.max(np.abs(got.u - ref["u"]) / (1.0 + np.abs(ref["u"]))) < 1e-5
    assert np.all(got.var_a > 0) and np.all(got.var_s > 0)
    if kl == "correct":
        assert np.all(got.u >= -1e-9)
    assert got.u.std() > 1e-3  # the labels are not trivially constant


def test_batched_labels_discrete_and_batch_size_invariant(
    discrete_dataset: EpisodeDataset,
) -> None:
    packed = pack(discrete_dataset)
    model_a, model_s = return_models(2, 3, context=3, seed=1)
    ref = reference_labels(model_a, model_s, packed, 3)
    for batch_size in (1, 7, 4096):
        got = label_uncertainty(model_a, model_s, packed, context=3, batch_size=batch_size)
        np.testing.assert_allclose(got.u, ref["u"], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(("n_layer", "positions"), [(1, "learned"), (3, "learned"), (2, "none")])
def test_batched_labels_equal_the_loop_for_other_trunks(
    box_dataset: EpisodeDataset, n_layer: int, positions: str
) -> None:
    packed = pack(box_dataset)
    model_a, model_s = return_models(3, 2, 5, seed=2, n_layer=n_layer, position_encoding=positions)
    ref = reference_labels(model_a, model_s, packed, 5)
    got = label_uncertainty(model_a, model_s, packed, context=5, batch_size=8)
    for key, value in ref.items():
        np.testing.assert_allclose(getattr(got, key), value, atol=1e-5, rtol=1e-5, err_msg=key)


def test_labels_use_eval_mode(box_dataset: EpisodeDataset) -> None:
    """The authors' GPT switched dropout on during estimation (docs/method.md §6); ours does not."""
    packed = pack(box_dataset)
    model_a, model_s = return_models(3, 2, context=4, dropout=0.5)
    model_a.train()
    model_s.train()
    first = label_uncertainty(model_a, model_s, packed, context=4)
    second = label_uncertainty(model_a, model_s, packed, context=4)
    assert model_a.training and model_s.training  # the mode is restored afterwards
    np.testing.assert_array_equal(first.u, second.u)
    ref = reference_labels(model_a, model_s, packed, 4)
    np.testing.assert_allclose(first.u, ref["u"], atol=1e-5, rtol=1e-5)


def test_resolve_threshold() -> None:
    u = np.random.default_rng(0).exponential(size=1000)
    assert resolve_threshold(u, 3.0, -1.0) == 3.0
    for q in (0.1, 0.5, 0.95):
        eps = resolve_threshold(u, 3.0, q)
        assert eps == pytest.approx(np.quantile(u, q))
        assert np.mean(u > eps) == pytest.approx(1 - q, abs=0.002)
    assert resolve_threshold(u, 2.0, 0.0) == 2.0  # outside (0, 1): eps as given
    assert resolve_threshold(u, 2.0, 1.0) == 2.0


# ---------------------------------------------------------------------------------------------
# Predictors


def test_kdtree_predictor_against_brute_force() -> None:
    rng = np.random.default_rng(0)
    states = rng.normal(size=(300, 4)).astype(np.float32)
    u = rng.exponential(size=300).astype(np.float32)
    queries = rng.normal(size=(50, 4)).astype(np.float32)
    for k in (1, 5, 12):
        predictor = KNNPredictor(states, u, eps=1.0, neighbours=k)
        dist = ((queries[:, None, :].astype(np.float64) - states[None]) ** 2).sum(-1)
        nearest = np.argsort(dist, axis=1)[:, :k]
        expected = u[nearest].astype(np.float64).mean(axis=1)
        np.testing.assert_allclose(predictor.score(queries), expected, rtol=1e-6)
        np.testing.assert_array_equal(predictor.uncertain(queries), expected > 1.0)
    # a dataset state is its own nearest neighbour
    one = KNNPredictor(states, u, eps=1.0, neighbours=1)
    np.testing.assert_allclose(one.score(states[:10]), u[:10])
    # a single state (1-D) works, and k larger than the data clamps to all of it
    assert one.score(states[3]).shape == (1,)
    few = KNNPredictor(states[:3], u[:3], eps=0.0, neighbours=10)
    np.testing.assert_allclose(few.score(queries[:2]), [u[:3].mean()] * 2, rtol=1e-6)


def test_heuristic_predictor_finds_the_separating_threshold() -> None:
    rng = np.random.default_rng(1)
    states = rng.normal(size=(1000, 3))
    labels = states[:, 1] > 0.4
    predictor = HeuristicPredictor.fit(states, labels, dims=(1,))
    assert predictor.dims == (1,) and predictor.below == (False,)
    assert predictor.thresholds[0] == pytest.approx(0.4, abs=0.1)
    assert np.mean(predictor.uncertain(states) == labels) > 0.97
    test = rng.normal(size=(500, 3))
    assert np.mean(predictor.uncertain(test) == (test[:, 1] > 0.4)) > 0.95
    # the other side
    below = HeuristicPredictor.fit(states, states[:, 2] < -0.5, dims=(2,))
    assert below.below == (True,)
    assert np.mean(below.uncertain(states) == (states[:, 2] < -0.5)) > 0.97
    np.testing.assert_array_equal(below.score(states), below.uncertain(states).astype(float))
    with pytest.raises(ValueError):
        HeuristicPredictor.fit(states, labels, dims=())
    with pytest.raises(ValueError):
        HeuristicPredictor.fit(states, labels, dims=(3,))


def test_network_predictor_learns_a_separable_label() -> None:
    rng = np.random.default_rng(2)
    states = rng.normal(size=(600, 2)).astype(np.float32)
    labels = states[:, 0] + 0.5 * states[:, 1] > 0.8  # about a fifth are uncertain
    predictor = NetworkPredictor.fit(states, labels, hidden=16, steps=300, seed=0)
    test = rng.normal(size=(400, 2)).astype(np.float32)
    test_labels = test[:, 0] + 0.5 * test[:, 1] > 0.8
    assert np.mean(predictor.uncertain(test) == test_labels) > 0.9
    scores = predictor.score(test)
    assert np.all((scores >= 0) & (scores <= 1))
    assert scores[test_labels].mean() > scores[~test_labels].mean() + 0.3


def _predictors() -> dict[str, object]:
    rng = np.random.default_rng(3)
    states = rng.normal(size=(200, 3)).astype(np.float32)
    u = rng.exponential(size=200).astype(np.float32)
    labels = states[:, 0] > 0.2
    return {
        "kdtree": KNNPredictor(states, u, eps=0.7, neighbours=4),
        "network": NetworkPredictor.fit(states, labels, hidden=8, steps=20, seed=0),
        "heuristic": HeuristicPredictor.fit(states, labels, dims=(0, 2)),
    }


@pytest.mark.parametrize("kind", ["kdtree", "network", "heuristic"])
def test_predictor_save_load_round_trip(tmp_path: Path, kind: str) -> None:
    predictor = _predictors()[kind]
    directory = tmp_path / "predictor"
    predictor.save(directory)  # type: ignore[attr-defined]
    loaded = load_predictor(directory)
    assert loaded.kind == kind
    queries = np.random.default_rng(4).normal(size=(64, 3)).astype(np.float32)
    np.testing.assert_array_equal(loaded.score(queries), predictor.score(queries))  # type: ignore[attr-defined]
    np.testing.assert_array_equal(loaded.uncertain(queries), predictor.uncertain(queries))  # type: ignore[attr-defined]


def test_load_predictor_refuses_unknown_kinds(tmp_path: Path) -> None:
    atomic_write_json(tmp_path / "predictor.json", {"kind": "oracle"})
    with pytest.raises(CheckpointError):
        load_predictor(tmp_path)
    with pytest.raises(CheckpointError):
        load_predictor(tmp_path / "absent")


def test_heuristic_predictor_survives_an_uninformative_dimension() -> None:
    rng = np.random.default_rng(0)
    states = rng.normal(size=(2000, 3))
    labels = states[:, 0] > 0.8
    alone = HeuristicPredictor.fit(states, labels, dims=(0,))
    assert np.mean(alone.uncertain(states) == labels) > 0.95
    with_noise = HeuristicPredictor.fit(states, labels, dims=(0, 2))
    assert np.mean(with_noise.uncertain(states) == labels) > 0.9
