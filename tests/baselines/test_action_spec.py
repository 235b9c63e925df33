"""Every saved baseline's policy loader refuses an env whose actions differ from the ones the
model was trained for, under one message (``unrest.baselines.common.check_action_spec``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tests.baselines import test_doc, test_splt, test_tt
from tests.baselines.test_baselines import CPU, dataset_of, small_config
from unrest.baselines import fit_baseline, load_baseline_policy
from unrest.baselines.doc import fit_doc, load_doc_policy
from unrest.baselines.splt import fit_splt
from unrest.baselines.splt_planner import load_splt_policy
from unrest.baselines.tt import fit_tt, load_tt_policy
from unrest.data.episode import ActionSpec
from unrest.data.windows import pack
from unrest.engine.checkpoint import CheckpointError


def _iql(dataset: Any, packed: Any, out: Path) -> Callable[..., Any]:
    config = small_config("iql", train={"steps": 1})
    fit_baseline("iql", dataset, packed, config, out, seed=0, device=CPU, progress=False)
    return lambda *args: load_baseline_policy("iql", out, *args)


def _doc(dataset: Any, packed: Any, out: Path) -> Callable[..., Any]:
    fit_doc(dataset, packed, test_doc.small(steps=1), out, seed=0, device=CPU, progress=False)
    return lambda *args: load_doc_policy(out, *args)


def _splt(dataset: Any, packed: Any, out: Path) -> Callable[..., Any]:
    fit_splt(dataset, packed, test_splt.small(steps=1), out, seed=0, device=CPU, progress=False)
    return lambda *args: load_splt_policy(out, *args)


def _tt(dataset: Any, packed: Any, out: Path) -> Callable[..., Any]:
    fit_tt(dataset, packed, test_tt.small(steps=1), out, seed=0, device=CPU, progress=False)
    return lambda *args: load_tt_policy(out, *args)


@pytest.mark.parametrize("fitted", [_iql, _doc, _splt, _tt], ids=["iql", "doc", "splt", "tt"])
def test_a_loader_refuses_other_actions(tmp_path: Path, fitted: Callable[..., Any]) -> None:
    dataset = dataset_of("box")
    packed = pack(dataset)
    load = fitted(dataset, packed, tmp_path)
    load(packed.norm, dataset.action_spec, 1, CPU)  # its own actions load
    other = ActionSpec(kind="box", dim=1, low=(-1.0,), high=(1.0,))
    with pytest.raises(CheckpointError, match=r"the model was trained for actions .*, not "):
        load(packed.norm, other, 1, CPU)
