"""The contract every baseline's config keeps: a help text on every field (what ``unrest fit
--help`` and ``--set`` errors show) and a dict round trip (what a run's JSON stores)."""

from __future__ import annotations

import pytest

from unrest.baselines import BASELINE_CONFIGS
from unrest.config import (
    ActConfig,
    DocConfig,
    EsperConfig,
    SpltConfig,
    TtConfig,
    field_help,
    from_dict,
    to_dict,
)

CONFIGS = {**BASELINE_CONFIGS, "esper": EsperConfig, "act": ActConfig, "doc": DocConfig,
           "splt": SpltConfig, "tt": TtConfig}  # fmt: skip


@pytest.mark.parametrize("method", sorted(CONFIGS))
def test_config_has_help_on_every_field_and_round_trips(method: str) -> None:
    cls = CONFIGS[method]
    helps = field_help(cls)
    assert any(k.startswith("train.") for k in helps), method  # every method trains
    assert all(h.split(" (default")[0].strip() for h in helps.values()), method
    assert from_dict(cls, to_dict(cls())) == cls()
