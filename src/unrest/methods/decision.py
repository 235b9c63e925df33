"""The entries of the methods whose policy is a decision model acted on by the planner
(``unrest.planning``): UNREST, DT, BC, ESPER and ACT.

ESPER's policy is a DT on expected-return labels, so it is planned as DT (its target counted
down), from the largest label at t = 0 unless a target is given. ACT's is a DT on advantage
labels, conditioned at every step on its predictor's c(s_t) (``unrest.baselines.act``), or on a
given target held constant.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from unrest.baselines.act import AdvantageTarget, fit_act, load_act
from unrest.baselines.esper import fit_esper
from unrest.config import ActConfig, EsperConfig, FitConfig, merge
from unrest.methods.batches import StepLabels
from unrest.methods.context import FitContext
from unrest.methods.guidance import stage_predictor, stage_truncated
from unrest.methods.policy import PolicyStage, condition_labels, return_labels, segmented_labels
from unrest.methods.registry import MethodEntry, Stage, register
from unrest.methods.returns import stage_returns, stage_uncertainty
from unrest.methods.shapes import LabelStage
from unrest.models.decision import Condition
from unrest.planning.planner import BatchPlanner
from unrest.runs import (
    GLOBAL_TARGETS,
    RunDirError,
    load_act_labels,
    load_decision_model,
    load_esper_labels,
    load_npz,
    load_return_model,
    read_data_document,
    stage_summary,
    summary_number,
)
from unrest.uncertainty.predictors import load_predictor


@dataclass(frozen=True)
class PlannerLoader:
    """The planner of a run whose ``policy`` stage saved a decision model; ``guidance``: load
    UNREST's truncated-return model, u_psi and the uncertain parts' policy (stages 4-5);
    ``advantage``: ACT's advantage target c(s) in place of a return-to-go; ``esper``: start
    from ESPER's largest label rather than the data's highest episode return."""

    guidance: bool = False
    advantage: bool = False
    esper: bool = False

    def __call__(
        self,
        run_dir: Path,
        config: FitConfig,
        n_envs: int,
        device: torch.device,
        overrides: Mapping[str, Any],
    ) -> BatchPlanner:
        planner_cfg = merge(config.planner, overrides) if overrides else config.planner
        data_doc, norm, spec = read_data_document(run_dir)
        policy = load_decision_model(run_dir / "policy", "policy", device)
        guided = self.guidance and planner_cfg.guided
        if guided and not policy.spec.dummy_trained:
            raise RunDirError(
                f"{run_dir}: its policy was trained without dummy tokens (fixed-horizon "
                "segmentation, or no step segmented uncertain), so guided planning would feed it "
                "an embedding it never learned; evaluate it with --set guided=false"
            )
        truncated = predictor = uncertain_policy = None
        table_path = run_dir / "policy" / GLOBAL_TARGETS
        global_targets = load_npz(table_path)["quantiles"] if table_path.is_file() else None
        if config.policy.global_return == "window" and planner_cfg.global_target == "countdown":
            raise ValueError(
                "global_target='countdown' counts an episode return down; this run's one-hot "
                "encodes window returns (policy.global_return=window): use "
                "global_target='quantile'"
            )
        if policy.spec.use_global_return and global_targets is None:
            planner_cfg = replace(planner_cfg, global_target="countdown")  # a run from before it
        # Runs from before the fit calibrated a hold: c for the paper's step flags (an uncertain
        # part lasts c steps past its last uncertain step), 1 for flags of whole parts.
        fallback = config.segmentation.min_uncertain if config.predictor.target == "step" else 1
        default_hold = fallback
        if self.guidance:
            truncated = load_return_model(run_dir / "truncated", "truncated", device)
            if planner_cfg.guided:
                predictor = load_predictor(run_dir / "predictor")
                default_hold = summary_number(run_dir, "predictor", "hold", int, default=fallback)
            if (run_dir / "policy" / "policy_uncertain.json").is_file():
                uncertain_policy = load_decision_model(
                    run_dir / "policy", "policy_uncertain", device
                )
        advantage_target = None
        if self.advantage:
            _, command = load_act(run_dir / "act", device)
            advantage_target = AdvantageTarget(command, norm.return_scale)
        default_target = (
            summary_number(run_dir, "esper", "default_target")
            if self.esper
            else data_doc["max_episode_return"]
        )
        return BatchPlanner(
            policy,
            norm,
            spec,
            planner_cfg,
            default_target=float(default_target),
            n_envs=n_envs,
            truncated=truncated,
            predictor=predictor,
            uncertain_policy=uncertain_policy,
            global_targets=global_targets,
            default_hold=default_hold,
            advantage_target=advantage_target,
        )


# ---------------------------------------------------------------------------------------------
# The stages' dependencies: a stage's config.json holds every section its result depends on,
# those of the stages it reads included, so that equal configurations mean equal results.


def _truncated_sections(config: FitConfig) -> tuple[str, ...]:
    # Window targets are read off the data; segment targets are stage 2's labels.
    if config.truncated.targets == "windows":
        return ("truncated", "segmentation")
    return ("returns", "truncated", "segmentation")


def _policy(
    condition: Condition,
    labels: Callable[[FitContext], StepLabels],
    sections: tuple[str, ...],
    **kw: Any,
) -> Stage:
    return Stage(
        "policy",
        PolicyStage(condition, labels, **kw),
        sections,
        train=lambda c: c.policy.train,
        data_parallel=True,
    )


def esper_labels(ctx: FitContext) -> StepLabels:
    """ESPER's expected-return labels stand in for R_t."""
    return condition_labels(ctx, load_esper_labels(ctx.run_dir)["expected_return"])


def act_labels(ctx: FitContext) -> StepLabels:
    """The advantage A_t of each step stands in for R_t."""
    return condition_labels(ctx, load_act_labels(ctx.run_dir)["advantage"])


def act_scale(ctx: FitContext) -> float:
    """ACT's DT divides its advantage token by its labels' scale (``unrest.baselines.act``)."""
    return float(stage_summary(ctx.run_dir, "act")["label_scale"])


UNREST = register(
    MethodEntry(
        "unrest",
        (
            Stage(
                "returns",
                stage_returns,
                ("returns",),
                train=lambda c: c.returns.train,
                data_parallel=True,
            ),
            Stage("uncertainty", stage_uncertainty, ("returns", "segmentation")),
            _policy("segmented", segmented_labels, ("returns", "segmentation", "policy")),
            Stage(
                "truncated", stage_truncated, _truncated_sections, train=lambda c: c.truncated.train
            ),
            Stage(
                "predictor",
                stage_predictor,
                ("returns", "segmentation", "predictor"),
                train=lambda c: c.predictor.network_steps,
            ),
        ),
        PlannerLoader(guidance=True),
    )
)
DT = register(
    MethodEntry("dt", (_policy("return_to_go", return_labels, ("policy",)),), PlannerLoader())
)
BC = register(MethodEntry("bc", (_policy("none", return_labels, ("policy",)),), PlannerLoader()))
ESPER = register(
    MethodEntry(
        "esper",
        (
            # each of its two trainings (clusters, labels) runs esper.train
            Stage(
                "esper", LabelStage("esper", "esper", fit_esper), ("esper",),
                train=lambda c: c.esper.train,
            ),
            _policy("return_to_go", esper_labels, ("esper", "policy")),
        ),
        PlannerLoader(esper=True),
        EsperConfig,
    )
)  # fmt: skip
ACT = register(
    MethodEntry(
        "act",
        (
            # each of its two trainings (critic, advantage target) runs act.train
            Stage("act", LabelStage("act", "act", fit_act), ("act",), train=lambda c: c.act.train),
            _policy("return_to_go", act_labels, ("act", "policy"), scale=act_scale),
        ),
        PlannerLoader(advantage=True),
        ActConfig,
    )
)
