"""The contract every baseline's config keeps: a help text on every field (what ``unrest fit
--help`` and ``--set`` errors show) and a dict round trip (what a run's JSON stores)."""

from __future__ import annotations

import dataclasses
import typing

import pytest

from unrest.baselines import BASELINE_CONFIGS
from unrest.config import FitConfig, Method, field_help, from_dict, to_dict

# Every method with a config section of its own in FitConfig (unrest, dt and bc share the
# stages' sections), so that a new baseline joins the contract by joining the config.
SECTIONS = {f.name for f in dataclasses.fields(FitConfig)}
HINTS = typing.get_type_hints(FitConfig)
CONFIGS = {m: HINTS[m] for m in typing.get_args(Method) if m in SECTIONS}


def test_every_baseline_has_a_config_section() -> None:
    assert set(CONFIGS) == set(typing.get_args(Method)) - {"unrest", "dt", "bc"}
    assert all(CONFIGS[m] is cls for m, cls in BASELINE_CONFIGS.items())


@pytest.mark.parametrize("method", sorted(CONFIGS))
def test_config_has_help_on_every_field_and_round_trips(method: str) -> None:
    cls = CONFIGS[method]
    helps = field_help(cls)
    assert any(k.startswith("train.") for k in helps), method  # every method trains
    assert all(h.split(" (default")[0].strip() for h in helps.values()), method
    assert from_dict(cls, to_dict(cls())) == cls()
