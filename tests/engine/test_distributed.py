"""Data-parallel fits: two gloo processes follow a one-process fit at the same global batch,
loss for loss, write the same files, and resume a one-process fit's checkpoint."""

from __future__ import annotations

import csv
import functools
import math
from pathlib import Path

import pytest
import torch

from tests.conftest import BOX_SPEC, random_dataset
from unrest.config import ConfigError, resolve_fit_config
from unrest.engine import distributed
from unrest.engine.checkpoint import load_tensors
from unrest.methods import config_class
from unrest.methods import policy as policy_stage
from unrest.pipeline.fit import check_batches, open_run, run_stage

STEPS, LR = 20, 1e-3
# Fixed before the first comparison ran. The two runs add the same terms in another order,
# so they differ by float32 rounding (~1e-7 relative) per step:
LOSS_RTOL = 1e-5  # per logged loss, on top of the CSV's rounding to 6 significant digits
WEIGHT_RTOL, WEIGHT_ATOL = 1e-5, 1e-5
# except in attention's key biases: their gradient is zero in exact arithmetic (softmax ignores
# a shift shared by every key), so each run's is rounding noise, which Adam scales up to steps
# of up to about lr; the bound is what 20 such steps can move.
KEY_BIAS_ATOL = 2 * LR * STEPS

TINY = [
    f"{part}.{key}={value}"
    for part in ("returns", "policy")
    for key, value in (
        ("train.steps", STEPS), ("train.batch_size", 16), ("train.warmup_steps", 5),
        ("train.lr", LR), ("train.log_every", 1), ("train.checkpoint_every", 100),
        ("gpt.n_layer", 1), ("gpt.n_head", 2), ("gpt.n_embd", 16), ("gpt.dropout", 0.0),
        ("context", 4),
    )
] + ["returns.ensemble_size=2", "returns.label_context=4"]  # fmt: skip


def _fit(out: str, method: str, stages: tuple[str, ...]) -> None:
    """One process's part of a fit (the test's own process, or a launched rank)."""
    config = resolve_fit_config(
        "tiny", None, TINY, config_class(method), method=method, device="cpu"
    )
    dataset = random_dataset(0, [30, 25, 40, 20, 35], obs_dim=3, spec=BOX_SPEC)
    with open_run(config, dataset, Path(out), progress=False, stages=stages) as ctx:
        for stage in stages:
            run_stage(ctx, stage)


def _losses(path: Path) -> list[tuple[int, float]]:
    with path.open() as f:
        return [(int(row["step"]), float(row["loss"])) for row in csv.DictReader(f)]


def _same_losses(one: Path, two: Path) -> float:
    """Every logged loss within the tolerance; the largest relative difference."""
    a, b = _losses(one), _losses(two)
    assert [s for s, _ in a] == [s for s, _ in b] == list(range(1, STEPS + 1))
    for (step, x), (_, y) in zip(a, b, strict=True):
        digit = 10 ** (math.floor(math.log10(abs(y))) - 5)  # one unit of the 6th digit
        assert abs(x - y) <= LOSS_RTOL * abs(y) + digit, (one.name, step, x, y)
    return max(abs(x - y) / abs(y) for (_, x), (_, y) in zip(a, b, strict=True))


def _same_weights(one: Path, two: Path) -> tuple[float, float]:
    """Same tensor names and shapes, weights within the tolerance; the largest difference
    outside the key biases and in them."""
    a, b = load_tensors(one, torch.device("cpu")), load_tensors(two, torch.device("cpu"))
    assert {k: v.shape for k, v in a.items()} == {k: v.shape for k, v in b.items()}
    largest = keys = 0.0
    for name, x in a.items():
        y = b[name]
        if name.endswith("qkv.bias"):  # [..., 3 * n_embd]: queries, keys, values
            d = x.shape[-1] // 3
            key = torch.zeros(3 * d, dtype=torch.bool)
            key[d : 2 * d] = True
            assert torch.allclose(x[..., key], y[..., key], rtol=0, atol=KEY_BIAS_ATOL), name
            keys = max(keys, float((x[..., key] - y[..., key]).abs().max()))
            x, y = x[..., ~key], y[..., ~key]
        torch.testing.assert_close(x, y, rtol=WEIGHT_RTOL, atol=WEIGHT_ATOL, msg=name)
        largest = max(largest, float((x - y).abs().max()))
    return largest, keys


def _files(run: Path) -> list[Path]:
    """What a fit wrote, less TensorBoard's event files (named by host and time)."""
    return sorted(p.relative_to(run) for p in run.rglob("*") if "tensorboard" not in p.parts)


@pytest.mark.slow  # three launches of two processes: about a minute of CPU
def test_two_processes_follow_one_and_resume_its_checkpoint(tmp_path: Path) -> None:
    one, two = tmp_path / "one", tmp_path / "two"
    stages = ("returns", "uncertainty")  # the second runs on rank 0 alone
    _fit(str(one / "unrest"), "unrest", stages)
    distributed.launch(2, _fit, str(two / "unrest"), "unrest", stages)
    _fit(str(one / "dt"), "dt", ("policy",))
    distributed.launch(2, _fit, str(two / "dt"), "dt", ("policy",))

    losses = [
        _same_losses(
            one / "unrest/returns/logs/returns.csv", two / "unrest/returns/logs/returns.csv"
        ),
        _same_losses(one / "dt/policy/logs/policy.csv", two / "dt/policy/logs/policy.csv"),
    ]
    models = [f"unrest/returns/model_{m}.safetensors" for m in "as"]
    diffs = [_same_weights(one / model, two / model) for model in models]
    diffs.append(
        _same_weights(one / "dt/policy/policy.safetensors", two / "dt/policy/policy.safetensors")
    )
    for run in (one, two):
        assert (run / "unrest/uncertainty/done.json").is_file()
        assert (run / "unrest/uncertainty/labels.npz").is_file()
        assert not (run / "dt/policy/checkpoints/policy").exists()
    # Only rank 0 wrote: one set of files, the same names as one process's.
    assert _files(one) == _files(two)

    # A one-process fit stopped at step 8, resumed by two processes.
    resumed = tmp_path / "resumed"
    with pytest.MonkeyPatch.context() as patch:  # interrupted: it keeps its checkpoint
        patch.setattr(policy_stage, "train", functools.partial(policy_stage.train, stop_after=8))
        patch.setattr(policy_stage, "clear_checkpoints", lambda *_: None)
        _fit(str(resumed), "dt", ("policy",))
    for name in ("done.json", "policy.safetensors", "policy.json"):
        (resumed / "policy" / name).unlink(missing_ok=True)
    assert (resumed / "policy/checkpoints/policy/latest.json").is_file()
    distributed.launch(2, _fit, str(resumed), "dt", ("policy",))
    losses.append(
        _same_losses(one / "dt/policy/logs/policy.csv", resumed / "policy/logs/policy.csv")
    )
    diffs.append(
        _same_weights(one / "dt/policy/policy.safetensors", resumed / "policy/policy.safetensors")
    )
    print(
        f"largest relative loss difference {max(losses):.3g}; largest weight difference "
        f"{max(d for d, _ in diffs):.3g}, in key biases {max(k for _, k in diffs):.3g}"
    )


def test_a_batch_that_does_not_split_is_refused() -> None:
    config = resolve_fit_config(
        "tiny",
        None,
        [*TINY, "policy.train.batch_size=15"],
        config_class("dt"),
        method="dt",
        device="cpu",
    )
    with pytest.raises(ConfigError, match="batch_size 15 does not split over 2 processes"):
        check_batches(config, ("policy",), 2)
