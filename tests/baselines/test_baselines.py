"""MARWIL, IQL and CQL: updates, resumption, save / load, the policy interface, and learning.

The learning tests use two tiny problems where a learner that uses the rewards must beat
behaviour cloning of a noisy behaviour policy:

* DoC's two-armed Bernoulli bandit (``unrest/BernoulliBandit-v0``): the behaviour policy pulls
  the bad arm 90% of the time, so BC pulls it too; Q-learning (IQL, CQL) sees arm 1 pays 0.9
  against arm 0's 0.1 and pulls arm 1. MARWIL's Monte-Carlo advantages give arm 0's lucky wins
  the same weight as arm 1's, so MARWIL only moves towards arm 1 (a known limit of
  return-weighted BC on stochastic outcomes, the DoC point), which is what its test checks.
* A one-step continuous bandit: reward 1 - |a - c| / 4 for context c in {-1, +1}, actions in
  [-2, 2]; the behaviour acts near -c 70% of the time and near c 30%, so BC's mean sits near
  -0.4 c while the reward-aware learners move towards c.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import unrest.envs
from tests.baselines.contract import unchanged_after_one_update
from unrest.baselines import (
    BASELINE_CONFIGS,
    CQLConfig,
    IQLConfig,
    MarwilConfig,
    build_baseline,
    fit_baseline,
    load_baseline_policy,
)
from unrest.baselines.act import build_act
from unrest.baselines.common import TransitionSampler, TwinQCritic, expectile_loss, transitions
from unrest.baselines.cql import conservative_penalty_discrete
from unrest.config import ActConfig, TrainConfig
from unrest.data.episode import ActionSpec, Episode, EpisodeDataset
from unrest.data.windows import pack
from unrest.engine.inference import inference
from unrest.engine.trainer import train
from unrest.evaluation.jobs import rollout

CPU = torch.device("cpu")
METHODS = ("marwil", "iql", "cql")
SMALL = (32, 32)


def small_config(method: str, **overrides: Any) -> Any:
    """A small, fast config of ``method``: 2 x 32 MLPs, a few hundred steps at lr 3e-3."""
    train_kw = {"lr": 3e-3, "batch_size": 128, "steps": 300, "checkpoint_every": 100}
    train_kw.update(overrides.pop("train", {}))
    cls = BASELINE_CONFIGS[method]
    return replace(cls(), train=TrainConfig(**train_kw), hidden=SMALL, **overrides)


# ---------------------------------------------------------------------------------------------
# Datasets


def bernoulli_bandit(n_episodes: int = 400, seed: int = 0) -> EpisodeDataset:
    """Episodes of ``unrest/BernoulliBandit-v0`` under DoC's behaviour policy, built directly
    (the env's layout: pull on step 1, paid then; a no-op step 2 that terminates)."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        arm = int(rng.random() < 0.1)  # behaviour: arm 1 with probability 0.1
        paid = float(rng.random() < (0.9 if arm else 0.1))
        after = [0.5, float(arm == 0), float(arm == 1), paid]
        obs = np.array([[0, 0, 0, 0], after, [1.0, *after[1:]]], np.float32)
        episodes.append(
            Episode(
                observations=obs,
                actions=np.array([arm, 0], np.int64),
                rewards=np.array([paid, 0.0], np.float32),
                terminations=np.array([False, True]),
                truncations=np.array([False, False]),
            )
        )
    spec = ActionSpec(kind="discrete", dim=1, n=2)
    return EpisodeDataset(tuple(episodes), obs_dim=4, action_spec=spec, name="bandit")


BOX = ActionSpec(kind="box", dim=1, low=(-2.0,), high=(2.0,))


def box_bandit(n_episodes: int = 400, seed: int = 0) -> EpisodeDataset:
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        c = float(rng.choice([-1.0, 1.0]))
        centre = c if rng.random() < 0.3 else -c
        a = float(np.clip(centre + rng.normal(0, 0.2), -2, 2))
        episodes.append(
            Episode(
                observations=np.array([[c, 0.0], [c, 1.0]], np.float32),
                actions=np.array([[a]], np.float32),
                rewards=np.array([1.0 - abs(a - c) / 4.0], np.float32),
                terminations=np.array([True]),
                truncations=np.array([False]),
            )
        )
    return EpisodeDataset(tuple(episodes), obs_dim=2, action_spec=BOX, name="box_bandit")


@pytest.fixture(scope="module")
def bandit() -> EpisodeDataset:
    return bernoulli_bandit()


@pytest.fixture(scope="module")
def boxband() -> EpisodeDataset:
    return box_bandit()


@pytest.fixture(scope="module")
def box_bc(boxband: EpisodeDataset, tmp_path_factory: pytest.TempPathFactory) -> torch.nn.Module:
    """Plain BC (MARWIL with beta = 0) of the box bandit, shared by the learners' tests."""
    return trained("marwil", boxband, tmp_path_factory.mktemp("bc"), beta=0.0)


def dataset_of(kind: str) -> EpisodeDataset:
    return bernoulli_bandit(60) if kind == "discrete" else box_bandit(60)


def trained(method: str, dataset: EpisodeDataset, tmp: Path, seed: int = 0, **kw: Any):
    config = small_config(method, **kw)
    module, loss_fn, _ = build_baseline(method, dataset, pack(dataset), config, CPU, seed)
    train(
        module,
        loss_fn,
        config.train,
        n_samples=len(dataset),
        work_dir=tmp,
        name=method,
        seed=seed,
        progress=False,
    )
    return module


# ---------------------------------------------------------------------------------------------
# Mechanics


@pytest.mark.parametrize("kind", ["discrete", "box"])
@pytest.mark.parametrize("method", METHODS)
def test_every_parameter_moves_after_one_update(tmp_path: Path, method: str, kind: str) -> None:
    dataset = dataset_of(kind)
    config = small_config(method, train={"steps": 1, "batch_size": 64})
    module, loss_fn, _ = build_baseline(method, dataset, pack(dataset), config, CPU)
    assert any(v.requires_grad for v in module.parameters()), "no trainable parameters"
    still = unchanged_after_one_update(tmp_path, module, loss_fn, config.train, 120, "m")
    assert not still, f"{method}/{kind}: unchanged after one update: {still}"
    # Target networks are not trainable (the optimiser never holds them) and only they.
    assert all(k.startswith("target_") for k, v in module.named_parameters() if not v.requires_grad)
    if method != "marwil":
        assert any(k.startswith("target_") for k, _ in module.named_parameters())


@pytest.mark.parametrize("method", METHODS)
def test_resume_is_bit_identical(tmp_path: Path, method: str) -> None:
    dataset = dataset_of("box")
    config = small_config(method, train={"steps": 6, "checkpoint_every": 2, "batch_size": 32})

    def run(work: Path, stop_after: int | None) -> torch.nn.Module:
        module, loss_fn, _ = build_baseline(method, dataset, pack(dataset), config, CPU, seed=3)
        train(module, loss_fn, config.train, n_samples=60, work_dir=work, name=method, seed=3,
              progress=False, stop_after=stop_after)  # fmt: skip
        return module

    straight = run(tmp_path / "a", None)
    run(tmp_path / "b", 3)  # interrupted after 3 steps (a checkpoint is written there)
    resumed = run(tmp_path / "b", None)
    sa, sb = straight.state_dict(), resumed.state_dict()
    assert sa.keys() == sb.keys()
    for name in sa:  # parameters, target networks and MARWIL's running normaliser
        assert torch.equal(sa[name], sb[name]), name


@pytest.mark.parametrize("kind", ["discrete", "box"])
@pytest.mark.parametrize("method", METHODS)
def test_fit_save_load_and_batch_policy(tmp_path: Path, method: str, kind: str) -> None:
    dataset = dataset_of(kind)
    packed = pack(dataset)
    config = small_config(method, train={"steps": 5, "batch_size": 16})
    summary = fit_baseline(
        method, dataset, packed, config, tmp_path, seed=1, device=CPU, progress=False
    )
    assert summary["steps"] == 5 and summary["method"] == method
    assert (tmp_path / f"{method}.safetensors").is_file()
    assert not (tmp_path / "checkpoints" / method).exists()
    obs = np.stack([ep.observations[0] for ep in dataset.episodes[:5]])
    obs = obs + np.random.default_rng(0).normal(0, 3, obs.shape).astype(np.float32)  # off-data
    p1 = load_baseline_policy(method, tmp_path, packed.norm, dataset.action_spec, 5, CPU)
    p2 = load_baseline_policy(method, tmp_path, packed.norm, dataset.action_spec, 5, CPU)
    p1.reset()
    p1.reset(target_return=3.0, rows=np.array([1, 3]))
    a1, a2 = p1.act(obs, np.zeros(5)), p2.act(obs, np.zeros(5))
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(a1, p1.act(obs, np.ones(5)))  # deterministic, stateless
    assert isinstance(p1.info, dict)
    if kind == "discrete":
        assert a1.shape == (5,) and a1.dtype == np.int64
        assert set(a1.tolist()) <= {0, 1}
    else:
        assert a1.shape == (5, 1) and a1.dtype == np.float32
        assert np.all(a1 >= -2.0) and np.all(a1 <= 2.0)
    # A second fit in the same directory with the same seed trains again to the same weights.
    fit_baseline(method, dataset, packed, config, tmp_path, seed=1, device=CPU, progress=False)
    p3 = load_baseline_policy(method, tmp_path, packed.norm, dataset.action_spec, 5, CPU)
    np.testing.assert_array_equal(a1, p3.act(obs, np.zeros(5)))


def test_box_actions_stay_in_bounds_when_tanh_saturates(tmp_path: Path) -> None:
    dataset = dataset_of("box")
    packed = pack(dataset)
    config = small_config("marwil", train={"steps": 1})
    fit_baseline("marwil", dataset, packed, config, tmp_path, seed=0, device=CPU, progress=False)
    policy = load_baseline_policy("marwil", tmp_path, packed.norm, BOX, 4, CPU)
    with torch.no_grad():
        last = policy.actor.policy.net[-1]  # type: ignore[union-attr, index]
        last.bias.fill_(1e3)  # tanh(1e3) == 1.0 exactly in float32
    actions = policy.act(np.zeros((4, 2), np.float32), np.zeros(4))
    assert np.all(actions <= 2.0) and np.all(actions >= -2.0)


def test_unknown_method_and_wrong_config_are_refused(tmp_path: Path) -> None:
    dataset = dataset_of("box")
    with pytest.raises(ValueError, match="unknown baseline"):
        build_baseline("sac", dataset, pack(dataset), IQLConfig(), CPU)
    with pytest.raises(TypeError, match="needs a CQLConfig"):
        build_baseline("cql", dataset, pack(dataset), IQLConfig(), CPU)


def test_defaults_are_the_papers() -> None:
    assert MarwilConfig().beta == 1.0 and MarwilConfig().vf_coeff == 1.0
    iql = IQLConfig()
    assert (iql.expectile, iql.temperature, iql.discount, iql.tau) == (0.7, 3.0, 0.99, 0.005)
    assert CQLConfig().discount == 0.99


# ---------------------------------------------------------------------------------------------
# Losses against their formulas


def test_expectile_loss_matches_the_plain_formula() -> None:
    diff = torch.linspace(-3, 3, 61)
    for tau in (0.5, 0.7, 0.9):
        expected = np.where(diff.numpy() > 0, tau, 1 - tau) * diff.numpy() ** 2
        np.testing.assert_allclose(expectile_loss(diff, tau).numpy(), expected, rtol=1e-6)
    # tau = 0.5 is half the squared error; the minimiser of the mean loss is the expectile,
    # which for tau > 0.5 lies above the mean.
    x = torch.tensor([0.0, 0.0, 0.0, 1.0])
    v = torch.zeros((), requires_grad=True)
    opt = torch.optim.SGD([v], lr=0.5)
    for _ in range(200):
        opt.zero_grad()
        expectile_loss(x - v, 0.9).mean().backward()
        opt.step()
    # Stationarity: 0.9 * (1 - v) = 0.1 * 3 v  =>  v = 0.9 / 1.2 = 0.75 (the mean is 0.25).
    assert v.item() == pytest.approx(0.75, abs=1e-4)


@pytest.mark.parametrize("kind", ["discrete", "box"])
def test_the_twin_q_critic_of_iql_and_act_matches_its_formula(kind: str) -> None:
    # One critic serves IQL and ACT: its tensors keep the names their saved runs hold, and its
    # loss is V's expectile regression on the min target Q plus each Q's TD error.
    dataset = dataset_of(kind)
    packed = pack(dataset)
    iql = build_baseline("iql", dataset, packed, small_config("iql"), CPU, seed=1)[0]
    act = build_act(dataset, packed, replace(ActConfig(), hidden=SMALL), CPU, seed=1)[0]
    critic = [f"{n}.net.{i}.{p}" for n in ("q1", "q2", "target_q1", "target_q2") for i in (0, 2, 4)
              for p in ("weight", "bias")]  # fmt: skip
    critic += [f"value.{i}.{p}" for i in (0, 2, 4) for p in ("weight", "bias")]
    assert sorted(act.state_dict()) == sorted(critic)
    assert {k for k in iql.state_dict() if not k.startswith("policy.")} == set(critic)
    batch = TransitionSampler(transitions(dataset, packed), CPU).sample(
        np.random.default_rng(0), 64
    )
    for module in (iql, act):
        assert isinstance(module, TwinQCritic)
        cfg = module.config
        loss, target_q, v = module.critic_loss(batch, cfg)  # the targets move first, then read
        s, a = batch.states, batch.action_targets
        with torch.no_grad():
            q_min = torch.minimum(module.target_q1(s, a), module.target_q2(s, a))
            td = (
                batch.rewards
                + cfg.discount * (1 - batch.dones) * module.value(batch.next_states)[:, 0]
            )
            u = q_min - module.value(s)[:, 0]
            expected = (torch.where(u < 0, 1 - cfg.expectile, cfg.expectile) * u**2).mean()
            expected += ((module.q1(s, a) - td) ** 2).mean() + ((module.q2(s, a) - td) ** 2).mean()
        torch.testing.assert_close(loss.detach(), expected)
        torch.testing.assert_close(target_q, q_min)
        torch.testing.assert_close(v.detach(), module.value(s)[:, 0].detach())


def test_discrete_cql_penalty_pushes_unseen_actions_down() -> None:
    q_all = torch.zeros(4, 3, requires_grad=True)
    data = torch.zeros(4, dtype=torch.int64)  # only action 0 in the data
    q_data = q_all.gather(-1, data[:, None])[:, 0]
    conservative_penalty_discrete(q_all, q_data).backward()
    assert q_all.grad is not None
    assert torch.all(q_all.grad[:, 1:] > 0)  # gradient descent lowers unseen actions' Q
    assert torch.all(q_all.grad[:, 0] < 0)  # and raises the data action's


@pytest.mark.parametrize("kind", ["discrete", "box"])
def test_cql_penalty_lowers_q_of_out_of_data_actions(tmp_path: Path, kind: str) -> None:
    """Trained with and without the penalty on the same data: Q of actions the data never
    takes ends lower with it, while the data actions keep comparable values."""
    if kind == "discrete":
        dataset = bernoulli_bandit(200)
        seen, unseen = torch.tensor([0]), torch.tensor([1])
        # Keep only arm-0 pulls: arm 1 is out of the data at the first state.
        dataset = EpisodeDataset(
            tuple(ep for ep in dataset.episodes if int(ep.actions[0]) == 0),
            obs_dim=4,
            action_spec=dataset.action_spec,
        )
    else:
        dataset = box_bandit(200)
        seen, unseen = torch.tensor([[0.5]]), torch.tensor([[-1.0]])  # raw a = 1 and -2
        dataset = EpisodeDataset(
            tuple(replace(ep, actions=np.clip(ep.actions, 0.5, 2.0)) for ep in dataset.episodes),
            obs_dim=2,
            action_spec=BOX,
        )
    packed = pack(dataset)
    s0 = torch.from_numpy(packed.states[:1])
    q = {}
    for alpha in (0.0, 5.0):
        key = "discrete_alpha" if kind == "discrete" else "alpha"
        module = trained(
            "cql", dataset, tmp_path / str(alpha), train={"steps": 200}, n_action_samples=4,
            **{key: alpha},
        )  # fmt: skip
        with inference(module):
            q[alpha] = (module.q1(s0, unseen).item(), module.q1(s0, seen).item())
    assert q[5.0][0] < q[0.0][0] - 0.5, q
    assert q[5.0][0] < q[5.0][1] - 0.5, q


# ---------------------------------------------------------------------------------------------
# Learning


def arm_one_probability(module: Any, state: torch.Tensor) -> float:
    with inference(module):
        return torch.softmax(module.policy.net(state), -1)[0, 1].item()


def test_marwil_weights_the_better_arm_more_than_bc(tmp_path: Path, bandit: EpisodeDataset) -> None:
    s0 = torch.from_numpy(pack(bandit).states[:1])
    probs = {}
    for beta in (0.0, 5.0):
        module = trained(
            "marwil", bandit, tmp_path / str(beta), beta=beta,
            moving_average_sqd_adv_norm_start=0.04,  # c = 0.2, on the scale of these returns
        )  # fmt: skip
        probs[beta] = arm_one_probability(module, s0)
    assert probs[0.0] == pytest.approx(0.1, abs=0.06)  # BC reproduces the behaviour policy
    assert probs[5.0] > probs[0.0] + 0.2, probs


def bandit_return(method: str, dataset: EpisodeDataset, out: Path, **kw: Any) -> float:
    """Fit, load, and roll out 60 episodes in the real env with 3 envs in lockstep."""
    packed = pack(dataset)
    fit_baseline(method, dataset, packed, small_config(method, **kw), out, seed=0, device=CPU,
                 progress=False)  # fmt: skip
    policy = load_baseline_policy(method, out, packed.norm, dataset.action_spec, 3, CPU)
    envs = [unrest.envs.make("unrest/BernoulliBandit-v0") for _ in range(3)]
    rows: list[dict[str, Any]] = []
    rollout(envs, policy, range(60), seed=0, on_result=rows.append)
    assert sorted(r["episode"] for r in rows) == list(range(60))
    return float(np.mean([r["return"] for r in rows]))


@pytest.fixture(scope="module")
def bandit_bc_return(bandit: EpisodeDataset, tmp_path_factory: pytest.TempPathFactory) -> float:
    return bandit_return("marwil", bandit, tmp_path_factory.mktemp("bc"), beta=0.0)


@pytest.mark.parametrize("method", ["iql", "cql"])
def test_q_learners_pull_the_good_arm_where_bc_does_not(
    tmp_path: Path, bandit: EpisodeDataset, bandit_bc_return: float, method: str
) -> None:
    # Rewards here are 0 or 1, so the references' settings for rewards in the hundreds (IQL's
    # 1000 / return-range scaling) or clipped Atari rewards (CQL's alpha = 1, whose penalty
    # would then outweigh a 0.8 reward gap) are scaled down to this problem.
    kw: dict[str, Any] = (
        {"normalize_rewards": False, "temperature": 10.0}
        if method == "iql"
        else {"discrete_alpha": 0.1}
    )
    ret = bandit_return(method, bandit, tmp_path, **kw)
    assert bandit_bc_return < 0.3  # BC pulls the bad arm (pays 0.1)
    assert ret > 0.7, (ret, bandit_bc_return)  # the good arm pays 0.9


@pytest.mark.parametrize("method", METHODS)
def test_box_learners_move_towards_the_rewarded_action(
    tmp_path: Path, boxband: EpisodeDataset, box_bc: torch.nn.Module, method: str
) -> None:
    packed = pack(boxband)
    states = torch.from_numpy(packed.norm.normalize(np.array([[-1.0, 0.0], [1.0, 0.0]])))
    best = np.array([-0.5, 0.5])  # c = -1, +1 in the scaled action space ([-2, 2] -> [-1, 1])
    kw: dict[str, Any] = {
        "marwil": {"beta": 5.0, "moving_average_sqd_adv_norm_start": 0.01},
        "iql": {"normalize_rewards": False, "temperature": 10.0, "train": {"steps": 600}},
        "cql": {"alpha": 0.2, "n_action_samples": 4},
    }[method]
    bc = box_bc
    learner = trained(method, boxband, tmp_path / method, **kw)
    with inference(bc), inference(learner):
        err_bc = np.abs(bc.act(states).numpy()[:, 0] - best).mean()
        err = np.abs(learner.act(states).numpy()[:, 0] - best).mean()
    assert err_bc > 0.4  # BC's mean sits between the two behaviour modes, near -0.4 c / 2
    assert err < err_bc - 0.2, (err, err_bc)
