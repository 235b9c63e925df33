"""Algorithm 1 step by step, on tiny random models and a scripted uncertainty predictor."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.stats import norm as normal

from unrest.config import GPTConfig, PlannerConfig
from unrest.data.episode import ActionSpec, NormStats
from unrest.data.windows import scale_actions
from unrest.models.decision import DecisionSpec, DecisionTransformer
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer
from unrest.planning.planner import BatchPlanner, Planner, normal_quantile
from unrest.uncertainty.segment import uncertain_parts

GPT_CFG = GPTConfig(n_layer=1, n_head=2, n_embd=16, dropout=0.0)
OBS, H = 3, 3
POLICY_CTX, TRUNC_CTX = 4, 3
BOX = ActionSpec(kind="box", dim=2, low=(-2.0, 0.0), high=(2.0, 4.0))
DISCRETE = ActionSpec(kind="discrete", dim=1, n=3)
NORM = NormStats(
    obs_mean=np.array([1.0, 0.0, -1.0], np.float32),
    obs_std=np.array([2.0, 1.0, 0.5], np.float32),
    return_scale=4.0,
)


ALGORITHM_1 = {"hold_uncertain": 1, "reset_span": "horizon", "global_target": "countdown"}


class ScriptedPredictor:
    """Uncertain flags from a script, one row per ``act`` call (``uncertain`` advances it)."""

    kind = "scripted"

    def __init__(self, flags: list[list[bool]]) -> None:
        self.flags = [np.asarray(f, bool) for f in flags]
        self.calls = 0
        self.seen: list[np.ndarray] = []

    def score(self, states: np.ndarray) -> np.ndarray:
        return np.where(self.flags[self.calls], 9.0, 0.1)

    def uncertain(self, states: np.ndarray) -> np.ndarray:
        self.seen.append(np.array(states))
        flags = self.flags[self.calls]
        self.calls += 1
        return flags

    def save(self, directory: Path) -> None:  # pragma: no cover - never saved
        raise NotImplementedError


class StatePredictor:
    """Uncertain when the first normalised state feature is positive."""

    kind = "state"

    def score(self, states: np.ndarray) -> np.ndarray:
        return np.atleast_2d(states)[:, 0].astype(np.float64)

    def uncertain(self, states: np.ndarray) -> np.ndarray:
        return self.score(states) > 0.0

    def save(self, directory: Path) -> None:  # pragma: no cover
        raise NotImplementedError


def make_policy(condition: str = "segmented", discrete: bool = False, seed: int = 0, **kw):
    torch.manual_seed(seed)
    spec = DecisionSpec(
        obs_dim=OBS,
        act_dim=3 if discrete else 2,
        discrete=discrete,
        context=POLICY_CTX,
        condition=condition,  # type: ignore[arg-type]
        gpt=GPT_CFG,
        horizon=H,
        use_global_return=condition == "segmented",
        return_bins=5,
        global_return_low=-10.0,
        global_return_high=10.0,
        return_scale=4.0,
        **kw,
    )
    return DecisionTransformer(spec).eval()


def make_truncated(seed: int = 1, act_dim: int = 2) -> ReturnTransformer:
    torch.manual_seed(seed)
    model = ReturnTransformer(
        ReturnModelSpec(
            obs_dim=OBS,
            act_dim=act_dim,
            context=TRUNC_CTX,
            read_at="state",
            n_members=1,
            gpt=GPT_CFG,
            span_horizon=H,
            target_mean=1.0,
            target_std=2.0,
        )
    )
    with torch.no_grad():  # make the predicted returns depend visibly on the history
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    return model.eval()


def make_planner(
    predictor=None,
    method: str = "unrest",
    n_envs: int = 1,
    discrete: bool = False,
    **config,
) -> BatchPlanner:
    # Algorithm 1 as the paper writes it; the tests of our deviations set them explicitly.
    cfg = replace(PlannerConfig(max_history=3, eta=0.7, **ALGORITHM_1), **config)
    return BatchPlanner(
        make_policy({"unrest": "segmented", "dt": "return_to_go", "bc": "none"}[method], discrete),
        NORM,
        DISCRETE if discrete else BOX,
        cfg,
        default_target=10.0,
        n_envs=n_envs,
        truncated=make_truncated(act_dim=3 if discrete else 2) if method == "unrest" else None,
        predictor=predictor,
    )


class PolicyInputs:
    """Records what the policy receives on every call."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.calls: list[dict[str, torch.Tensor]] = []
        model.register_forward_pre_hook(self._hook, with_kwargs=True)

    def _hook(self, module, args, kwargs):
        names = ("states", "actions")
        self.calls.append({**dict(zip(names, args, strict=False)), **kwargs})


def expected_span_return(truncated: ReturnTransformer, states: list, actions: list) -> float:
    """R^h_phi(tau, H, s_t, eta) computed here from the steps the planner has seen."""
    width = min(TRUNC_CTX, 3 + 1)
    s = torch.from_numpy(np.stack(states[-width:]))[None]
    a = torch.from_numpy(np.stack([*actions[-width + 1 :], np.zeros(2, np.float32)][-width:]))
    spans = torch.full((1, len(s[0])), H)
    with torch.no_grad():
        mean, var = truncated.predict(s, a[None], spans)
    return float(mean[0, 0, -1] + normal.ppf(0.7) * var[0, 0, -1].sqrt())


def test_normal_quantile() -> None:
    for p in (0.05, 0.5, 0.7, 0.975):
        assert normal_quantile(p) == pytest.approx(normal.ppf(p), abs=1e-9)


# script:     t = 1  2  3  4  5  6  7  8  9  10 11
FLAGS = [0, 0, 0, 0, 1, 0, 0, 1, 1, 0, 0]
RESET = [1, 0, 0, 1, 0, 1, 0, 0, 1, 1, 0]  # t=1; after h = 1; after an uncertain step
SPAN = [3, 2, 1, 3, 2, 3, 2, 1, 3, 3, 2]  # h_t the planner keeps
COND = [3, 2, 1, 3, 0, 3, 2, 0, 0, 3, 2]  # what the policy is conditioned on (0: dummy)


def _run_script(flags: list[int], guided: bool = True):
    rng = np.random.default_rng(0)
    predictor = ScriptedPredictor([[bool(f)] for f in flags]) if guided else None
    batch = make_planner(predictor, guided=guided)
    planner = Planner(batch)
    inputs = PolicyInputs(batch.policy)
    planner.reset(target_return=10.0)
    obs = rng.normal(size=(len(flags), OBS)).astype(np.float32) * 2
    rewards = rng.normal(size=len(flags))
    states, actions, records = [], [], []
    for t in range(len(flags)):
        states.append(NORM.normalize(obs[t]))
        prediction = expected_span_return(batch.truncated, states, actions)
        reward_in = 99.0 if t == 0 else rewards[t - 1]  # the first reward is ignored
        action = planner.act(obs[t], reward_in)
        actions.append(scale_actions(action, np.array(BOX.low), np.array(BOX.high)))
        records.append(
            {
                "info": planner.info,
                "prediction": prediction,
                "history": {
                    k: getattr(batch.history, k)[0, : batch.history.length[0]].copy()
                    for k in ("spans", "returns", "global_returns", "states")
                },
                "policy_in": inputs.calls[-1],
                "length": int(batch.history.length[0]),
                "span": int(batch.span[0]),
            }
        )
    return records, rewards


def test_algorithm_1_step_by_step() -> None:
    records, rewards = _run_script(FLAGS)
    span_target = None
    conditions, cond_returns = [], []
    for t, rec in enumerate(records):
        info = rec["info"]
        # 1. global target
        assert info["global_target"] == pytest.approx(10.0 - rewards[:t].sum(), abs=1e-9)
        # 2. reset or count down
        span_target = rec["prediction"] if RESET[t] else span_target - rewards[t - 1]
        # 3. dummy exactly at uncertain steps
        assert info["uncertain"] == bool(FLAGS[t])
        assert info["h"] == COND[t]
        if FLAGS[t]:
            assert np.isnan(info["span_target"])
        else:
            assert info["span_target"] == pytest.approx(span_target, abs=1e-5)
        conditions.append(COND[t])
        cond_returns.append(0.0 if FLAGS[t] else span_target)
        # what the policy holds in its history (at most max_history + 1 = 4 steps)
        hist = rec["history"]
        keep = min(t + 1, 4)
        assert rec["length"] == keep
        np.testing.assert_array_equal(hist["spans"], conditions[-keep:])
        np.testing.assert_allclose(hist["returns"], cond_returns[-keep:], atol=1e-5)
        globals_ = [10.0 - rewards[:k].sum() for k in range(t + 1)]
        np.testing.assert_allclose(hist["global_returns"], globals_[-keep:], atol=1e-5)
        # and what the policy actually received, up to the current step
        policy_in = rec["policy_in"]
        width = min(POLICY_CTX, 4)
        read = keep - 1 - max(keep - width, 0)
        seen = policy_in["spans"][0, : read + 1].tolist()
        assert seen == conditions[-(read + 1) :]
        np.testing.assert_allclose(
            policy_in["returns"][0, : read + 1].numpy(), cond_returns[-(read + 1) :], atol=1e-5
        )
        np.testing.assert_allclose(
            policy_in["global_returns"][0, : read + 1].numpy(),
            globals_[-(read + 1) :],
            atol=1e-5,
        )
    # the span the planner keeps followed the countdown table, dummy steps included
    assert [rec["info"]["h"] for rec in records] == COND
    assert [rec["span"] for rec in records] == SPAN


def test_first_step_uncertain_then_reset() -> None:
    flags = [1, 0, 0, 0, 0]
    records, rewards = _run_script(flags)
    assert [r["info"]["h"] for r in records] == [0, 3, 2, 1, 3]
    # t = 2 resets with a fresh prediction, t = 3 counts down from it
    assert records[1]["info"]["span_target"] == pytest.approx(records[1]["prediction"], abs=1e-5)
    assert records[2]["info"]["span_target"] == pytest.approx(
        records[1]["prediction"] - rewards[1], abs=1e-5
    )
    assert records[4]["info"]["span_target"] == pytest.approx(records[4]["prediction"], abs=1e-5)


def test_consecutive_uncertain_steps_keep_the_dummy() -> None:
    flags = [0, 1, 1, 1, 0, 0]
    records, _ = _run_script(flags)
    assert [r["info"]["h"] for r in records] == [3, 0, 0, 0, 3, 2]
    np.testing.assert_array_equal(records[-1]["history"]["spans"], [0, 0, 3, 2])
    np.testing.assert_allclose(records[-1]["history"]["returns"][:2], [0.0, 0.0])
    assert records[4]["info"]["span_target"] == pytest.approx(records[4]["prediction"], abs=1e-5)


def test_unguided_planning_never_uses_the_dummy() -> None:
    records, rewards = _run_script([0] * 8, guided=False)
    assert [r["info"]["h"] for r in records] == [3, 2, 1, 3, 2, 1, 3, 2]
    for rec in records:
        assert not rec["info"]["uncertain"]
        assert np.all(rec["history"]["spans"] > 0)
    for t in (0, 3, 6):
        assert records[t]["info"]["span_target"] == pytest.approx(records[t]["prediction"], 1e-5)
    assert records[4]["info"]["span_target"] == pytest.approx(
        records[3]["prediction"] - rewards[3], abs=1e-5
    )


def test_unguided_ignores_a_predictor() -> None:
    predictor = ScriptedPredictor([[True]] * 5)
    planner = Planner(make_planner(predictor, guided=False))
    for _t in range(5):
        planner.act(np.zeros(OBS), 0.0)
        assert planner.info["h"] > 0
    assert predictor.calls == 0


def test_predictor_reads_normalised_states() -> None:
    predictor = ScriptedPredictor([[False]] * 2)
    planner = Planner(make_planner(predictor))
    obs = np.array([3.0, 1.0, 0.0], np.float32)
    planner.act(obs, 0.0)
    np.testing.assert_allclose(predictor.seen[0][0], [1.0, 1.0, 2.0])


def test_dt_planner_counts_down_from_the_target() -> None:
    batch = make_planner(method="dt")
    planner = Planner(batch)
    inputs = PolicyInputs(batch.policy)
    rewards = [0.0, 1.5, -0.5, 2.0, 1.0, 0.25]
    planner.reset(target_return=7.0)
    expected = []
    for t, r in enumerate(rewards):
        planner.act(np.full(OBS, float(t)), r)
        expected.append(7.0 - sum(rewards[1 : t + 1]))
        assert planner.info["global_target"] == pytest.approx(expected[-1])
        keep = min(t + 1, 4)
        np.testing.assert_allclose(batch.history.returns[0, :keep], expected[-keep:], atol=1e-6)
        read = keep - 1
        received = inputs.calls[-1]["returns"][0, : read + 1].numpy()
        np.testing.assert_allclose(received, expected[-(read + 1) :], atol=1e-6)
        assert planner.info["h"] == 0 and np.isnan(planner.info["span_target"])
    # the default target: the configured one, else the data's best episode return
    planner.reset()
    planner.act(np.zeros(OBS), 5.0)
    assert planner.info["global_target"] == 10.0
    configured = Planner(make_planner(method="dt", target_return=3.0))
    configured.act(np.zeros(OBS), 0.0)
    assert configured.info["global_target"] == 3.0


def test_bc_planner_acts_without_returns() -> None:
    planner = Planner(make_planner(method="bc"))
    for t in range(6):
        action = planner.act(np.full(OBS, 0.1 * t), 1.0)
        assert action.shape == (2,)
    assert np.all(planner.batch.history.returns == 0)


def test_an_unrest_planner_needs_its_models() -> None:
    with pytest.raises(ValueError):
        BatchPlanner(
            make_policy(),
            NORM,
            BOX,
            PlannerConfig(),
            1.0,
            predictor=None,
            truncated=make_truncated(),
        )
    with pytest.raises(ValueError):
        BatchPlanner(make_policy(), NORM, BOX, PlannerConfig(guided=False), 1.0)


def test_history_never_exceeds_max_history_plus_one() -> None:
    for max_history in (0, 2, 5):
        batch = make_planner(StatePredictor(), max_history=max_history)
        planner = Planner(batch)
        obs = np.random.default_rng(0).normal(size=(12, OBS)).astype(np.float32)
        for t in range(12):
            planner.act(obs[t], 0.5)
            length = int(batch.history.length[0])
            assert length == min(t + 1, max_history + 1)
            # the kept steps are the latest ones, oldest first
            np.testing.assert_allclose(
                batch.history.states[0, :length], NORM.normalize(obs[t + 1 - length : t + 1])
            )


@pytest.mark.parametrize("method", ["unrest", "dt", "bc"])
def test_batched_planner_equals_single_planners(method: str) -> None:
    rng = np.random.default_rng(5)
    steps, n = 10, 3
    obs = rng.normal(size=(steps, n, OBS)).astype(np.float32) * 2
    rewards = rng.normal(size=(steps, n))
    resets = {3: ([1], 4.0), 6: ([2, 0], -2.0)}  # step -> (rows, new target)
    batch = make_planner(StatePredictor(), method=method, n_envs=n)
    singles = [Planner(make_planner(StatePredictor(), method=method)) for _ in range(n)]
    batch.reset(target_return=5.0)
    for p in singles:
        p.reset(target_return=5.0)
    saw_uncertain = saw_certain = False
    for t in range(steps):
        if t in resets:
            rows, target = resets[t]
            batch.reset(target_return=target, rows=np.array(rows))
            for r in rows:
                singles[r].reset(target_return=target)
        actions = batch.act(obs[t], rewards[t])
        assert actions.shape == (n, 2)
        for i, p in enumerate(singles):
            single = p.act(obs[t, i], float(rewards[t, i]))
            np.testing.assert_allclose(actions[i], single, atol=1e-5, rtol=1e-5)
            assert batch.info["h"][i] == p.info["h"]
            assert batch.info["global_target"][i] == pytest.approx(p.info["global_target"])
            np.testing.assert_allclose(
                batch.info["span_target"][i], p.info["span_target"], atol=1e-5
            )
            saw_uncertain |= bool(batch.info["uncertain"][i])
            saw_certain |= not bool(batch.info["uncertain"][i])
    if method == "unrest":
        assert saw_uncertain and saw_certain


def test_discrete_actions_are_ints_in_range() -> None:
    batch = make_planner(StatePredictor(), n_envs=2, discrete=True)
    obs = np.random.default_rng(1).normal(size=(8, 2, OBS)).astype(np.float32)
    for t in range(8):
        actions = batch.act(obs[t], np.zeros(2))
        assert actions.dtype == np.int64 and actions.shape == (2,)
        assert np.all((actions >= 0) & (actions < 3))
        # the history holds the one-hot of the chosen action
        pos = batch.history.length - 1
        held = batch.history.actions[np.arange(2), pos]
        np.testing.assert_array_equal(held, np.eye(3)[actions])
    single = Planner(make_planner(StatePredictor(), discrete=True))
    action = single.act(obs[0, 0], 0.0)
    assert isinstance(action, int) and 0 <= action < 3


def test_box_actions_stay_within_bounds() -> None:
    batch = make_planner(StatePredictor(), n_envs=4)
    with torch.no_grad():  # saturate the tanh head
        batch.policy.head.weight.zero_()
        batch.policy.head.bias.copy_(torch.tensor([50.0, -50.0]))
    obs = np.random.default_rng(2).normal(size=(6, 4, OBS)).astype(np.float32) * 3
    low, high = np.array(BOX.low), np.array(BOX.high)
    for t in range(6):
        actions = batch.act(obs[t], np.ones(4))
        assert actions.shape == (4, 2)
        assert np.all(actions >= low - 1e-5) and np.all(actions <= high + 1e-5)
    # saturated at the bounds
    np.testing.assert_allclose(actions[:, 0], high[0], atol=1e-3)
    np.testing.assert_allclose(actions[:, 1], low[1], atol=1e-3)


def test_actions_are_deterministic() -> None:
    a, b = make_planner(StatePredictor()), make_planner(StatePredictor())
    a.policy.train()  # even a model left in training mode acts in eval mode
    obs = np.random.default_rng(3).normal(size=(5, 1, OBS)).astype(np.float32)
    for t in range(5):
        np.testing.assert_array_equal(a.act(obs[t], np.zeros(1)), b.act(obs[t], np.zeros(1)))


def test_discrete_sampling_is_seeded_and_in_range() -> None:
    obs = np.random.default_rng(4).normal(size=(30, 2, OBS)).astype(np.float32)

    def actions(seed: int) -> np.ndarray:
        batch = make_planner(
            StatePredictor(), n_envs=2, discrete=True, deterministic=False, sample_seed=seed
        )
        with torch.no_grad():  # flat logits: every choice equally likely
            batch.policy.head.weight.zero_()
            batch.policy.head.bias.zero_()
        return np.stack([batch.act(obs[t], np.zeros(2)) for t in range(30)])

    a, b, c = actions(0), actions(0), actions(1)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.dtype == np.int64 and np.all((a >= 0) & (a < 3))
    assert set(a.flatten().tolist()) == {0, 1, 2}


def test_high_eta_gives_finite_actions() -> None:
    planner = Planner(make_planner(StatePredictor(), eta=0.99))
    for _t in range(5):
        action = planner.act(np.full(OBS, -3.0), 0.0)  # certain: the R^h condition is used
        assert np.all(np.isfinite(action))
        assert np.isfinite(planner.info["span_target"])


def test_separate_uncertain_policy_acts_only_at_uncertain_steps() -> None:
    flags = [[False, True], [True, False], [False, False], [True, True]]
    cfg = PlannerConfig(max_history=3, **ALGORITHM_1)
    main, bc = make_policy("segmented"), make_policy("none", seed=3)
    with torch.no_grad():  # two policies with constant, distinguishable actions
        for model, value in ((main, 0.5), (bc, -0.5)):
            model.head.weight.zero_()
            model.head.bias.fill_(float(np.arctanh(value)))
    batch = BatchPlanner(
        main,
        NORM,
        BOX,
        cfg,
        default_target=1.0,
        n_envs=2,
        truncated=make_truncated(),
        predictor=ScriptedPredictor(flags),
        uncertain_policy=bc,
    )
    low, high = np.array(BOX.low), np.array(BOX.high)
    for step in flags:
        actions = batch.act(np.zeros((2, OBS)), np.zeros(2))
        model_actions = scale_actions(actions, low, high)
        expected = np.where(np.array(step)[:, None], -0.5, 0.5)
        np.testing.assert_allclose(model_actions, np.broadcast_to(expected, (2, 2)), atol=1e-5)


def test_holding_the_dummy_for_c_steps_mirrors_the_training_segmentation() -> None:
    flags = [0, 1, 0, 0, 0, 0, 1, 0, 0]
    c = 3
    predictor = ScriptedPredictor([[bool(f)] for f in flags])
    planner = Planner(make_planner(predictor, hold_uncertain=c))
    planner.reset(target_return=10.0)
    rng = np.random.default_rng(0)
    spans = []
    for _ in flags:
        planner.act(rng.normal(size=OBS).astype(np.float32), 0.5)
        spans.append(planner.info["h"])
    # The same steps an uncertain part of the training segmentation covers (c steps from
    # each uncertain step), and after it the span restarts at H and counts down.
    expected_parts = uncertain_parts(np.array(flags, bool), c)
    assert [h == 0 for h in spans] == list(expected_parts)
    horizon = planner.batch.horizon
    assert spans[0] == horizon and spans[4] == horizon and spans[5] == horizon - 1
