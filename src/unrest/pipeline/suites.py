"""The benchmark's suites: the scenarios a method is evaluated on, the entries of the tables
(the paper's methods, ablations, variants and sensitivity points) and the suites' sizes.

Data only: ``unrest.pipeline.benchmark`` runs a suite and ``unrest.pipeline.tables`` lays out
its tables, and both read it from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from unrest.config import TRAINED_MODELS, Method


@dataclass(frozen=True)
class Scenario:
    """Where a method is evaluated: one town, routes split evenly over the weathers."""

    name: str
    town: str
    weathers: tuple[str, ...]


@dataclass(frozen=True)
class Entry:
    """One row of a table: a method with config settings and planner overrides."""

    name: str
    method: Method
    table: str  # "main", "ablation" or "variants"
    settings: tuple[str, ...] = ()  # --set assignments for fit
    planner: tuple[tuple[str, Any], ...] = ()  # PlannerConfig overrides at evaluation
    base: str | None = None  # the entry whose fitted stages this one may reuse
    sweep: tuple[str, float] | None = None  # (parameter, value) of a sensitivity point


@dataclass(frozen=True)
class Suite:
    name: str
    collect_episodes: int
    eval_episodes: int  # per scenario and seed, for Table 1's entries and the expert
    side_eval_episodes: int  # per scenario and seed, for the ablations, variants and sensitivity
    preset: str
    settings: tuple[str, ...]  # applied to every entry
    env_kwargs: tuple[tuple[str, Any], ...]  # shared by collection and evaluation
    scenarios: tuple[Scenario, ...]
    entries: tuple[Entry, ...]
    collect: tuple[tuple[str, Any], ...] = ()  # unrest.config.CollectConfig's non-defaults


# The paper evaluates on its most complex training town under two training weathers, and on a
# new town under the two new weathers (App. E.2).
SCENARIOS = (
    Scenario("train_town", "irregular", ("WetNoon", "ClearSunset")),
    Scenario("new_town", "suburb", ("SoftRainSunset", "WetSunset")),
)

ENTRIES = (
    Entry("BC", "bc", "main"),
    Entry("MARWIL", "marwil", "main"),
    Entry("CQL", "cql", "main"),
    Entry("IQL", "iql", "main"),
    Entry("DT", "dt", "main"),
    Entry("ESPER", "esper", "main"),
    Entry("ACT", "act", "main"),
    Entry("DoC", "doc", "main"),
    Entry("SPLT", "splt", "main"),
    Entry("TT", "tt", "main"),
    Entry("UNREST", "unrest", "main"),
    Entry("w/o global-return embedding", "unrest", "ablation",
          ("policy.use_global_return=false",), base="UNREST"),
    Entry("w/o return-span embedding", "unrest", "ablation",
          ("policy.use_span_embedding=false",), base="UNREST"),
    Entry("w/o ensemble", "unrest", "ablation", ("returns.ensemble_size=1",)),
    Entry("w/o guided planning", "unrest", "ablation", planner=(("guided", False),),
          base="UNREST"),
    Entry("return-span token", "unrest", "variants", ("policy.span_as_token=true",),
          base="UNREST"),
    # Its policy never saw the dummy token, so it runs unguided (the planner refuses otherwise).
    Entry("fixed-horizon segmentation", "unrest", "variants", ("segmentation.mode=fixed",),
          planner=(("guided", False),), base="UNREST"),
    Entry("separate BC in uncertain parts", "unrest", "variants",
          ("policy.uncertain_policy=separate_bc",), base="UNREST"),
    Entry("advantage-reweighted BC", "unrest", "variants",
          ("policy.uncertain_weighting=advantage",), base="UNREST"),
    Entry("dummy token for the flagged step only (Algorithm 1)", "unrest", "variants",
          planner=(("hold_uncertain", 1),), base="UNREST"),
    Entry("network predictor", "unrest", "variants", ("predictor.kind=network",),
          base="UNREST"),
    Entry("heuristic predictor", "unrest", "variants",
          ("predictor.kind=heuristic", "predictor.heuristic_dims=[1,3,13,14]"), base="UNREST"),
    *(Entry(f"H = {h}", "unrest", "sensitivity", (f"segmentation.horizon={h}",),
            base="UNREST", sweep=("H", float(h))) for h in (50, 200)),
    *(Entry(f"eps = q{q}", "unrest", "sensitivity", (f"segmentation.eps_quantile={q}",),
            base="UNREST", sweep=("eps quantile", q)) for q in (0.9, 0.99)),
)  # fmt: skip
# The UNREST entry's own point on each sensitivity curve (the suites' settings).
BASE_SWEEP = {"H": 100.0, "eps quantile": 0.95}

# Every decision model of the town suites acts on the current observation alone: policy
# context 1 (DT, BC, UNREST's policy, ESPER's and ACT's) and TT planning from no past
# transition. It is the fix of the copycat problem of imitation from observation histories
# (Wen et al. 2020, https://arxiv.org/abs/2010.14876), the "inertia" of driving imitation
# (Codevilla et al. 2019, https://arxiv.org/abs/1904.08980): the past actions in the window
# predict the next one, so a policy that stands keeps standing. BC at tiny, 2,000 steps, on
# the stochastic town's data (dev seeds 7,000,000+, results/curves/README.md): 9 of 10
# episodes ended blocked with 5 past steps in its context, none from the observation alone.
# The return models keep their windows (they estimate, they do not act). Ours. A history
# without the past actions (policy.past_actions=false) was measured and not kept: at the
# paper-cpu suite's settings it cost DT 8.1 DS on 100 paired dev episodes (results/history).
TOWN_SETTINGS = ("policy.context=1", "tt.context_transitions=0")
# The town runs at 10 Hz for minutes: the paper's c = 20 and H = 100 apply as they are.
SUITES = {
    "smoke": Suite(
        name="smoke", collect_episodes=24, eval_episodes=2, side_eval_episodes=2, preset="tiny",
        settings=(*TOWN_SETTINGS, *(f"{m}.train.steps=150" for m in TRAINED_MODELS),
                  "segmentation.eps_quantile=0.95", "predictor.network_steps=100",
                  # SPLT plans 4 plans 1 step ahead, not 32 x 3, on the towns' long episodes
                  "splt.horizon=1", "splt.world_bits=1", "splt.policy_bits=1",
                  # TT's beam search re-runs its GPT per planned token: 2 beams, 1 step ahead
                  "tt.beam=2", "tt.horizon=1", "tt.expand=1"),
        env_kwargs=(("route_length", (120.0, 220.0)),),
        scenarios=SCENARIOS, entries=ENTRIES,
    ),
    "paper": Suite(
        # 30 episodes per scenario and seed for Table 1, the headline comparison; 10 for the
        # side tables, which drive the first 10 of the same routes.
        name="paper", collect_episodes=400, eval_episodes=30, side_eval_episodes=10,
        preset="paper",
        settings=(*TOWN_SETTINGS, *(f"{m}.train.max_steps=20000" for m in TRAINED_MODELS),
                  "policy.train.max_steps=40000", "segmentation.eps_quantile=0.95"),
        env_kwargs=(), scenarios=SCENARIOS, entries=ENTRIES,
    ),
    # The paper suite at the CPU scale of the learning curves (results/curves/README.md): the
    # tiny preset's models at equal budgets (the fair preset: every optimiser step of every
    # Table-1 method reads 640 transitions, the networks each acts with hold 103k-113k
    # trainable parameters; unrest.pipeline.budgets, docs/usage.md "Budgets"; the committed
    # results/paper ran at tiny) at 2,000 optimiser steps per model, where every method's
    # curve peaked at tiny on the curves' own evaluation seeds (ACT's critic keeps the
    # preset's 3,000: its TD backups need more steps than a regression), on 200 autopilot
    # episodes. The planners and CQL are
    # cut so that 3 seeds fit a working session on 2 cores (CPU per town step or per optimiser
    # step on one free core, results/paper/README.md):
    # * TT plans one transition ahead with 4 beams and 1 draw each: a town transition is 41
    #   tokens, and its beam search at the tiny preset's beam 8, horizon 3 took 397 ms a step
    #   (19.5 at horizon 1, 11.1 at beam 4 and expand 1). Planning from no past transition, one
    #   step ahead, reads 2 transitions at most, so it trains on windows of 2: 0.14 s a step
    #   against 0.6-0.8 for the preset's 6.
    # * SPLT plans one step ahead: 5.9 ms a step against 21.8 at the preset's horizon 3.
    # * CQL's penalty samples 4 actions per kind, not JaxCQL's 10: 0.11 s a step against 0.24.
    "paper-cpu": Suite(
        name="paper-cpu", collect_episodes=200, eval_episodes=30, side_eval_episodes=10,
        preset="fair",
        settings=(*TOWN_SETTINGS,
                  *(f"{m}.train.steps=2000" for m in TRAINED_MODELS if m != "act"),
                  "segmentation.eps_quantile=0.95",
                  "tt.horizon=1", "tt.beam=4", "tt.expand=1", "tt.context=2",
                  "splt.horizon=1", "cql.n_action_samples=4"),
        env_kwargs=(), scenarios=SCENARIOS, entries=ENTRIES,
        # DART data (results/dart: BC +20.4 DS [+15.1, +25.7] on 100 paired dev episodes, DT
        # -0.6 [-8.2, +7.4]): kept by issue 24's rule, a paired difference above 0.
        collect=(("dart_noise", 0.1),),
    ),
}  # fmt: skip
