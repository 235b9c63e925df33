"""Options that were silently ignored or said what the code does not do: refused in one line,
or made true."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

import unrest.pipeline.collect
from tests.reliability.conftest import invoke
from tests.reliability.test_one_line import one_line, refused_unchanged

ENV = "unrest/ToyDriving-v0"


def test_evaluate_the_expert_refuses_a_run(toy_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval.jsonl"
    line = refused_unchanged(
        tmp_path, "evaluate", "--policy", "expert", "--run", toy_run, "--env", ENV,
        "--episodes", 1, "--out", out, "--n-envs", 1, "--quiet",
    )  # fmt: skip
    assert "--run applies to --policy run, not to --policy expert" in line
    assert not out.exists()


def test_collect_refuses_an_unknown_suffix_before_rolling_out(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("episodes rolled out for an output that cannot be written")

    monkeypatch.setattr(unrest.pipeline.collect, "expert_dataset", never)
    line = refused_unchanged(
        tmp_path, "collect", "--env", ENV, "--episodes", 2, "--out", tmp_path / "x.csv"
    )
    assert "unknown dataset format '.csv'" in line and ".npz" in line and "Minari" in line
    assert not any(tmp_path.iterdir())


def test_report_refuses_a_directory_that_holds_no_run(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    line = refused_unchanged(tmp_path, "report", tmp_path)
    assert "no run.json" in line and "no runs/" in line
    assert not (tmp_path / "figures").exists()


def test_steps_reaches_the_predictor_network_too() -> None:
    from unrest.cli.fit import _resolve

    cfg = _resolve("unrest", "tiny", None, None, None, None, 20)
    assert cfg.predictor.network_steps == 20
    assert {cfg.returns.train.steps, cfg.policy.train.steps, cfg.truncated.train.steps} == {20}


def test_steps_refuses_a_set_of_the_predictor_network_steps(
    small_data: Path, tmp_path: Path
) -> None:
    code, output = invoke(
        "fit", "--data", small_data, "--out", tmp_path / "run", "--preset", "tiny",
        "--steps", 20, "--set", "predictor.network_steps=300",
    )  # fmt: skip
    assert "predictor.network_steps is set by --steps" in one_line(code, output)
    assert not (tmp_path / "run").exists()


def test_ctrl_c_in_collect_says_it_starts_over(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(unrest.pipeline.collect, "expert_dataset", interrupted)
    code, output = invoke("collect", "--env", ENV, "--episodes", 2, "--out", tmp_path / "d.npz")
    assert code == 130
    assert output == "interrupted; nothing was written (collect starts over)\n"


def test_a_minari_dataset_has_the_float32_action_space_of_its_data(tmp_path: Path) -> None:
    from minari.dataset.minari_storage import MinariStorage

    out = tmp_path / "toy"
    code, output = invoke("collect", "--env", ENV, "--episodes", 2, "--out", out, "--quiet")
    assert code == 0, output
    space = MinariStorage.read(out / "data").action_space
    assert space.dtype == np.float32


def test_weights_follow_the_umask_as_every_other_file(tmp_path: Path) -> None:
    from unrest.engine.checkpoint import save_tensors
    from unrest.files import atomic_write_bytes

    mask = os.umask(0o002)
    try:
        save_tensors(tmp_path / "model.safetensors", {"w": torch.zeros(2)})
        atomic_write_bytes(tmp_path / "doc.json", b"{}")
    finally:
        os.umask(mask)
    modes = {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir()}
    assert modes == {"model.safetensors": 0o664, "doc.json": 0o664}
