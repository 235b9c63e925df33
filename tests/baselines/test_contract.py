"""The contract every method's config keeps: a help text on every field (what ``unrest fit
--help`` and ``--set`` errors show) and a dict round trip (what a run's JSON stores)."""

from __future__ import annotations

import dataclasses
import typing

import pytest

from unrest.config import FitConfig, field_help, from_dict, to_dict
from unrest.methods import method_entry, registered

# Every registered method with a config section of its own (unrest, dt and bc share the
# stages' sections), so that a new method joins the contract by joining the registry.
# Read at collection, so that a method a test registers for a while does not join them.
METHODS = registered()
CONFIGS = {m: method_entry(m).config for m in METHODS if method_entry(m).config is not None}


def test_every_baseline_has_a_config_section() -> None:
    assert set(CONFIGS) == set(METHODS) - {"unrest", "dt", "bc"}
    hints = typing.get_type_hints(FitConfig)
    sections = {f.name for f in dataclasses.fields(FitConfig)}
    assert all(m in sections and hints[m] is cls for m, cls in CONFIGS.items())


@pytest.mark.parametrize("method", sorted(CONFIGS))
def test_config_has_help_on_every_field_and_round_trips(method: str) -> None:
    cls = CONFIGS[method]
    assert cls is not None
    helps = field_help(cls)
    assert any(k.startswith("train.") for k in helps), method  # every method trains
    assert all(h.split(" (default")[0].strip() for h in helps.values()), method
    assert from_dict(cls, to_dict(cls())) == cls()
