"""Training budgets of Table 1's methods: every network each one trains, its trainable
parameters, the transitions one optimiser step reads and the FLOPs of that step.

The models are built as their fits build them, at a config's sizes and a dataset's observation
and action sizes (the town's: 37 observation floats, a Box of 2 actions), with no data: the
standardisations a fit reads off its data are buffers, not parameters, and change no count.

Units (issue 24, "fair budgets"):

* **batch**: transitions per optimiser step. A sequence model's batch of B windows of T steps
  reads B x T transitions (a TT window of T transitions, an ESPER or DoC batch of B episode
  segments of at most T steps: B x T at most); a transition model's batch of B reads B.
* **policy parameters**: the trainable parameters of the networks a method acts with at test
  time (the decision transformer of BC, DT, UNREST, ESPER and ACT; IQL's, MARWIL's and CQL's
  actor; DoC's policy, prior and value, which pick its latent and act on it; SPLT's policy
  and world transformers, which its planner rolls out; TT's GPT). The networks that only
  train them (critics, value nets, return ensembles, encoders, label models) are listed
  beside them.
* **FLOPs per step**: 6 x parameters x tokens read (forward and backward, one pass per token;
  a transition is 1 token of an MLP or GRU, ``tokens_per_step`` of a decision transformer,
  2 of a return transformer or SPLT's, ``obs + act + 2`` of TT's). It leaves out attention's
  quadratic term, target networks' forwards and CQL's sampled actions: an order, not a count.

``python scripts/budgets.py [--suite paper-cpu] [--preset tiny]`` prints the tables.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from torch import nn

from unrest.baselines.act import ActCritic, AdvantageCommand
from unrest.baselines.cql import CQL
from unrest.baselines.doc import DocModel
from unrest.baselines.esper import EsperClusters, ReturnHead
from unrest.baselines.iql import IQL
from unrest.baselines.marwil import Marwil
from unrest.baselines.splt import Splt, SpltSpec
from unrest.baselines.tt import TrajectoryModel
from unrest.config import FitConfig, resolve_fit_config
from unrest.data.episode import ActionSpec
from unrest.envs.town.config import OBS_DIM
from unrest.models.decision import Condition, DecisionSpec, DecisionTransformer
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer
from unrest.pipeline.suites import SUITES, Suite

TOWN_OBS_DIM = OBS_DIM
TOWN_ACTION = ActionSpec("box", 2, (-0.6, 0.0), (0.6, 15.0))
"""The town's spaces (``unrest.envs.town.TownEnv``: 37 observation floats; steering and target
speed; the bounds change no count)."""

TABLE_1 = ("bc", "marwil", "cql", "iql", "dt", "esper", "act", "doc", "splt", "tt", "unrest")
"""Table 1's methods, in its order (``unrest.pipeline.suites.ENTRIES``, table "main")."""


@dataclass(frozen=True)
class Network:
    """One trained network (or a group trained in one optimiser step) of a method."""

    name: str
    params: int  # trainable
    batch: int  # transitions per optimiser step
    tokens_per_transition: int
    acts: bool  # a network the method acts with at test time

    @property
    def flops(self) -> int:
        return 6 * self.params * self.batch * self.tokens_per_transition


@dataclass(frozen=True)
class MethodBudget:
    method: str
    networks: tuple[Network, ...]

    @property
    def policy_params(self) -> int:
        return sum(n.params for n in self.networks if n.acts)

    @property
    def other_params(self) -> int:
        return sum(n.params for n in self.networks if not n.acts)

    @property
    def batches(self) -> tuple[int, ...]:
        """The distinct batches (transitions per step) of its trainings."""
        return tuple(sorted({n.batch for n in self.networks}))

    @property
    def policy_flops(self) -> int:
        return sum(n.flops for n in self.networks if n.acts)

    @property
    def flops(self) -> int:
        return sum(n.flops for n in self.networks)


def trainable(modules: nn.Module | Iterable[nn.Module | nn.Parameter]) -> int:
    """Trainable parameters of a module, or of modules and parameters together."""
    items = [modules] if isinstance(modules, nn.Module) else list(modules)
    total = 0
    for item in items:
        params = [item] if isinstance(item, nn.Parameter) else list(item.parameters())
        total += sum(p.numel() for p in params if p.requires_grad)
    return total


def _decision(config: FitConfig, obs_dim: int, spec: ActionSpec, condition: Condition) -> Network:
    p = config.policy
    d = DecisionSpec(
        obs_dim=obs_dim,
        act_dim=spec.model_dim,
        discrete=spec.is_discrete,
        context=p.context,
        condition=condition,
        gpt=p.gpt,
        horizon=config.segmentation.horizon,
        use_span_embedding=p.use_span_embedding,
        span_as_token=p.span_as_token,
        use_global_return=p.use_global_return and condition == "segmented",
        return_bins=p.return_bins,
    )
    model = DecisionTransformer(d)
    return Network(
        "policy (decision transformer)",
        trainable(model),
        p.train.batch_size * p.context,
        d.tokens_per_step,
        acts=True,
    )


def _mlp(name: str, params: int, batch: int, acts: bool) -> Network:
    return Network(name, params, batch, 1, acts)


def _networks(config: FitConfig, obs_dim: int, spec: ActionSpec) -> tuple[Network, ...]:
    m = config.method
    if m in ("bc", "dt"):
        return (_decision(config, obs_dim, spec, "none" if m == "bc" else "return_to_go"),)
    if m == "unrest":
        r, t = config.returns, config.truncated
        base = ReturnModelSpec(obs_dim, spec.model_dim, r.context, "state", r.ensemble_size, r.gpt)
        ensembles = 2 * trainable(ReturnTransformer(base))  # A and S, one optimiser
        truncated = ReturnTransformer(
            ReturnModelSpec(
                obs_dim, spec.model_dim, t.context, "state", 1, t.gpt,
                span_horizon=config.segmentation.horizon,
            )
        )  # fmt: skip
        nets = [
            Network(
                f"return ensembles A and S ({r.ensemble_size} members each)",
                ensembles, r.train.batch_size * r.context, 2, acts=False,
            ),
            _decision(config, obs_dim, spec, "segmented"),
            Network(
                "truncated-return model", trainable(truncated), t.train.batch_size * t.context,
                2, acts=False,
            ),
        ]  # fmt: skip
        if config.predictor.kind == "network":
            raise ValueError("budgets count the kd-tree predictor (trains nothing) only")
        return tuple(nets)
    if m == "marwil":
        mc = config.marwil
        marwil = Marwil(obs_dim, spec, mc)
        b = mc.train.batch_size
        return (
            _mlp("policy", trainable(marwil.policy), b, True),
            _mlp("value", trainable(marwil.value), b, False),
        )
    if m == "iql":
        ic = config.iql
        iql = IQL(obs_dim, spec, ic)
        b = ic.train.batch_size
        return (
            _mlp("policy", trainable(iql.policy), b, True),
            _mlp("twin Q and V", trainable([iql.q1, iql.q2, iql.value]), b, False),
        )
    if m == "cql":
        qc = config.cql
        cql = CQL(obs_dim, spec, qc)
        b = qc.train.batch_size
        actor = trainable(cql.actor)
        return (
            _mlp("actor", actor, b, True),
            _mlp("twin Q and temperature", trainable(cql) - actor, b, False),
        )
    if m == "esper":
        ec = config.esper
        b = ec.train.batch_size * ec.segment
        return (
            _mlp("clusters (encoder, action, adversary)",
                 trainable(EsperClusters(obs_dim, spec, ec)), b, False),
            _mlp("expected-return head", trainable(ReturnHead(obs_dim, ec)), b, False),
            _decision(config, obs_dim, spec, "return_to_go"),
        )  # fmt: skip
    if m == "act":
        ac = config.act
        b = ac.train.batch_size
        return (
            _mlp("critic (twin Q and V)", trainable(ActCritic(obs_dim, spec, ac)), b, False),
            _mlp("advantage target c(s)", trainable(AdvantageCommand(obs_dim, ac)), b, False),
            _decision(config, obs_dim, spec, "return_to_go"),
        )
    if m == "doc":
        dc = config.doc
        doc = DocModel(obs_dim, spec, dc)
        b = dc.train.batch_size * dc.segment
        acting = trainable([doc.policy, doc.prior, doc.value])
        return (
            _mlp("policy, prior and value", acting, b, True),
            _mlp("future encoder and energies", trainable(doc) - acting, b, False),
        )
    if m == "splt":
        sc = config.splt
        splt_spec = SpltSpec(
            obs_dim, spec.model_dim, spec.is_discrete, sc.gpt, sc.window, sc.world_bits,
            sc.policy_bits, (0.0,) * obs_dim, (1.0,) * obs_dim, 0.0, 1.0, 0.0, 1.0,
        )  # fmt: skip
        splt = Splt(splt_spec, sc)
        b = sc.train.batch_size * sc.window
        acting = trainable([splt.policy, splt.world])
        return (
            Network("policy and world transformers", acting, b, 2, True),
            Network("latent encoder", trainable(splt) - acting, b, 2, False),
        )
    if m == "tt":
        tc = config.tt
        tt = TrajectoryModel(obs_dim, spec, tc)
        return (Network("GPT over transitions", trainable(tt), tc.train.batch_size * tc.context,
                        tt.width, True),)  # fmt: skip
    raise ValueError(f"no budget for method {m!r}; Table 1's: {', '.join(TABLE_1)}")


def method_budget(
    config: FitConfig, obs_dim: int = TOWN_OBS_DIM, action: ActionSpec = TOWN_ACTION
) -> MethodBudget:
    """The networks ``config.method`` trains at ``config``'s sizes, for these spaces."""
    return MethodBudget(config.method, _networks(config, obs_dim, action))


def suite_budgets(
    suite: Suite | str = "paper-cpu",
    preset: str | None = None,
    obs_dim: int = TOWN_OBS_DIM,
    action: ActionSpec = TOWN_ACTION,
) -> dict[str, MethodBudget]:
    """Each Table-1 method's budget at a suite's config (its preset, or ``preset``, under its
    settings and its main entry's: what ``unrest benchmark`` fits)."""
    s = SUITES[suite] if isinstance(suite, str) else suite
    entry = {e.method: e for e in s.entries if e.table == "main"}
    return {
        m: method_budget(
            resolve_fit_config(
                preset or s.preset, assignments=[*s.settings, *entry[m].settings], method=m
            ),
            obs_dim,
            action,
        )
        for m in TABLE_1
    }


def within(values: Iterable[float], tolerance: float = 0.2) -> bool:
    """Every value within ``tolerance`` of every other: max <= (1 + tolerance) x min."""
    v = list(values)
    return max(v) <= (1.0 + tolerance) * min(v)


def _si(x: float) -> str:
    for unit, scale in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(x) >= scale:
            return f"{x / scale:.3g}{unit}"
    return f"{x:.3g}"


def budget_table(budgets: dict[str, MethodBudget]) -> str:
    """A Markdown table: per method its policy parameters, the other networks' parameters, the
    batches (transitions per step) and FLOPs per step of its policy and of all its trainings."""
    rows = [
        "| method | policy params | other params | batch (transitions / step) "
        "| policy GFLOPs / step | all GFLOPs / step |",
        "|---|---:|---:|---|---:|---:|",
    ]
    for m, b in budgets.items():
        batches = ", ".join(str(x) for x in b.batches)
        rows.append(
            f"| {m} | {b.policy_params:,} | {b.other_params:,} | {batches} "
            f"| {b.policy_flops / 1e9:.3g} | {b.flops / 1e9:.3g} |"
        )
    return "\n".join(rows)


def network_table(budgets: dict[str, MethodBudget]) -> str:
    """A Markdown table with one row per network of every method."""
    rows = [
        "| method | network | acts | params | batch | tokens / transition | FLOPs / step |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    for m, b in budgets.items():
        for n in b.networks:
            rows.append(
                f"| {m} | {n.name} | {'yes' if n.acts else 'no'} | {n.params:,} | {n.batch:,} "
                f"| {n.tokens_per_transition} | {_si(n.flops)} |"
            )
    return "\n".join(rows)
