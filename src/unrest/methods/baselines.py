"""The entries of IQL, CQL, DoC, SPLT and TT (``unrest.baselines``); MARWIL, the worked
example, has a module of its own (``unrest.methods.marwil``)."""

from __future__ import annotations

from unrest.baselines.doc import fit_doc, load_doc_policy
from unrest.baselines.splt import fit_splt
from unrest.baselines.splt_planner import load_splt_policy
from unrest.baselines.tt import fit_tt, load_tt_policy
from unrest.config import CQLConfig, DocConfig, IQLConfig, SpltConfig, TtConfig
from unrest.methods.registry import register
from unrest.methods.shapes import baseline_entry, trained_entry

register(baseline_entry("iql", IQLConfig))
register(baseline_entry("cql", CQLConfig))
# DoC's policy settings: deterministic, n_samples; SPLT's: its planner's; TT's: beam, horizon,
# expand, context_transitions.
register(trained_entry("doc", DocConfig, fit_doc, load_doc_policy))
register(trained_entry("splt", SpltConfig, fit_splt, load_splt_policy))
register(trained_entry("tt", TtConfig, fit_tt, load_tt_policy))
