"""The training plan a fit logs before any step: steps per stage, the cap named."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from unrest.config import resolve_fit_config
from unrest.data.episode import EpisodeDataset
from unrest.pipeline.fit import prepare_run, training_plan


def test_the_paper_preset_on_a_small_dataset_is_capped() -> None:
    plan = training_plan(resolve_fit_config("paper"), 3368)
    assert plan["returns"] == (200_000, 207_830)
    assert set(plan) == {"returns", "policy", "truncated", "predictor"}  # the trained stages


def test_the_plan_is_logged_before_training(
    box_dataset: EpisodeDataset, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    config = resolve_fit_config("paper", method="dt")
    with caplog.at_level(logging.INFO, logger="unrest"):
        prepare_run(config, box_dataset, tmp_path / "run", progress=False)
    (message,) = [r.getMessage() for r in caplog.records if r.getMessage().startswith("plan:")]
    assert "optimiser steps per stage: policy" in message
