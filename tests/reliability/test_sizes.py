"""Sizes that cannot fit (a context, an ensemble, return bins, a batch, heads x width) are
refused from an estimate of memory before anything is allocated, with the estimate."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.reliability.conftest import FIT_DT, TINY_UNREST, invoke
from unrest.config import ConfigError, resolve_fit_config
from unrest.config.memory import check_fits, estimates
from unrest.methods import method_entry


@pytest.mark.parametrize(
    ("method", "assignment", "stage"),
    [
        ("dt", "policy.context=100000", "policy"),
        ("dt", "policy.train.batch_size=10000000", "policy"),
        ("dt", "policy.return_bins=1000000000", "policy"),
        ("dt", "policy.gpt.n_embd=1048576", "policy"),
        ("unrest", "returns.ensemble_size=100000", "returns"),
        ("unrest", "truncated.context=1000000", "truncated"),
    ],
)
def test_a_size_that_cannot_fit_is_refused_before_training(
    method: str, assignment: str, stage: str, small_data: Path, tmp_path: Path
) -> None:
    fit = FIT_DT if method == "dt" else ["fit", *TINY_UNREST]
    out = tmp_path / "run"
    code, output = invoke(*fit, "--set", assignment, "--data", small_data, "--out", out)
    lines = [line for line in output.splitlines() if not line.startswith("threads:")]
    assert code == 2, output
    assert len(lines) == 1 and lines[0].startswith(f"error: {stage}: about "), output
    assert "GiB to train" in lines[0] and "available" in lines[0], output
    assert not out.exists()


def test_the_estimate_grows_with_each_size_and_the_tiny_preset_fits() -> None:
    def total(**sets: str) -> int:
        config = resolve_fit_config("tiny", None, [f"{k}={v}" for k, v in sets.items()])
        stages = method_entry(config.method).stage_names
        return sum(e.total for e in estimates(config, stages, obs_dim=6, act_dim=1))

    base = total()
    for key, value in [
        ("policy.context", 40),
        ("policy.train.batch_size", 512),
        ("policy.return_bins", 5000),
        ("policy.gpt.n_embd", 256),
        ("returns.ensemble_size", 50),
    ]:
        assert total(**{key: str(value)}) > base, key
    config = resolve_fit_config("tiny", None, [])
    check_fits(config, method_entry("unrest").stage_names, 6, 1, available=2**30)  # a GiB is plenty
    with pytest.raises(ConfigError, match=r"more than the 0\.0 GiB available"):
        check_fits(config, method_entry("unrest").stage_names, 6, 1, available=1024)
    unrest_stages = method_entry("unrest").stage_names
    check_fits(config, unrest_stages, 6, 1, available=None)  # memory unknown: no check
