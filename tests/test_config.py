"""Configuration: validation names the key, assignments, presets, dict round trip."""

from __future__ import annotations

import json

import pytest

from unrest.config import (
    PRESETS,
    ConfigError,
    FitConfig,
    GPTConfig,
    PlannerConfig,
    from_dict,
    merge,
    parse_assignment,
    resolve_fit_config,
    to_dict,
    validate,
)


@pytest.mark.parametrize(
    ("assignment", "key"),
    [
        ("returns.nonsense=1", "returns.nonsense"),
        ("nonsense=1", "nonsense"),
        ("policy.gpt.n_layers=2", "policy.gpt.n_layers"),
    ],
)
def test_unknown_key_is_refused_by_name(assignment: str, key: str) -> None:
    with pytest.raises(ConfigError, match=f"'{key}'"):
        resolve_fit_config(assignments=[assignment])


@pytest.mark.parametrize(
    ("assignment", "key"),
    [
        ("policy.use_global_return=1", "policy.use_global_return"),  # int is not a bool
        ('returns.ensemble_size="5"', "returns.ensemble_size"),
        ("returns.ensemble_size=2.5", "returns.ensemble_size"),
        ("returns.ensemble_size=true", "returns.ensemble_size"),
        ('segmentation.eps="big"', "segmentation.eps"),
        ("segmentation.eps=true", "segmentation.eps"),
        ("segmentation.mode=sometimes", "segmentation.mode"),
        ("predictor.kind=forest", "predictor.kind"),
        ("predictor.heuristic_dims=3", "predictor.heuristic_dims"),
        ('predictor.heuristic_dims=[1, "a"]', "predictor.heuristic_dims[1]"),
        ("planner.target_return=high", "planner.target_return"),
        ("returns=3", "returns"),
    ],
)
def test_wrong_type_is_refused_by_name(assignment: str, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        resolve_fit_config(assignments=[assignment])
    assert str(err.value).startswith(key)


@pytest.mark.parametrize(
    ("assignment", "key"),
    [
        ("segmentation.eps=-0.1", "segmentation.eps"),
        ("segmentation.min_uncertain=0", "segmentation.min_uncertain"),
        ("segmentation.horizon=0", "segmentation.horizon"),
        ("returns.ensemble_size=0", "returns.ensemble_size"),
        ("returns.mask_prob=0", "returns.mask_prob"),
        ("returns.mask_prob=1.01", "returns.mask_prob"),
        ("returns.discount=1.5", "returns.discount"),
        ("policy.gpt.n_embd=30", "policy.gpt.n_embd"),  # default n_head is 8
        ("truncated.gpt.n_embd=30", "truncated.gpt.n_embd"),
        ("policy.train.lr=0", "policy.train.lr"),
        ("planner.eta=0", "planner.eta"),
        ("planner.eta=1.5", "planner.eta"),
        ("segmentation.eps_quantile=0", "segmentation.eps_quantile"),
        ("segmentation.eps_quantile=1.0", "segmentation.eps_quantile"),
        ("segmentation.eps_quantile=1.5", "segmentation.eps_quantile"),
        ("returns.gpt.dropout=0.95", "returns.gpt.dropout"),
    ],
)
def test_out_of_range_is_refused_by_name(assignment: str, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        resolve_fit_config(assignments=[assignment])
    assert str(err.value).startswith(key)


def test_log_var_bounds_must_be_ordered() -> None:
    with pytest.raises(ConfigError, match="min_log_var"):
        resolve_fit_config(assignments=["returns.min_log_var=5", "returns.max_log_var=4"])


def test_boundary_values_are_accepted() -> None:
    cfg = resolve_fit_config(
        assignments=[
            "segmentation.eps=0",
            "segmentation.min_uncertain=1",
            "segmentation.horizon=1",
            "returns.ensemble_size=1",
            "returns.mask_prob=1.0",
            "segmentation.eps_quantile=0.9",
            "policy.gpt.n_embd=24",
            "policy.gpt.n_head=3",
        ]
    )
    assert cfg.segmentation.eps == 0.0
    assert cfg.segmentation.min_uncertain == 1
    assert cfg.returns.mask_prob == 1.0
    assert cfg.segmentation.eps_quantile == 0.9
    assert (cfg.policy.gpt.n_embd, cfg.policy.gpt.n_head) == (24, 3)


def test_parse_assignment_dotted_keys_and_json_values() -> None:
    assert parse_assignment("a.b.c=1") == {"a": {"b": {"c": 1}}}
    assert parse_assignment("x=2.5") == {"x": 2.5}
    assert parse_assignment("x=true") == {"x": True}
    assert parse_assignment("x=null") == {"x": None}
    assert parse_assignment("x=[1, 2]") == {"x": [1, 2]}
    assert parse_assignment('x="5"') == {"x": "5"}
    assert parse_assignment("x=kdtree") == {"x": "kdtree"}  # not JSON: kept as a string
    assert parse_assignment("x=a=b") == {"x": "a=b"}  # split at the first '='
    assert parse_assignment(" x =3") == {"x": 3}
    with pytest.raises(ConfigError):
        parse_assignment("no_equals_sign")
    with pytest.raises(ConfigError):
        parse_assignment("=3")


def test_assignments_reach_the_right_fields() -> None:
    cfg = resolve_fit_config(
        assignments=[
            "segmentation.eps=2.5",
            "predictor.heuristic_dims=[0, 3]",
            "planner.target_return=7",
            "policy.gpt.n_layer=3",
            "predictor.kind=network",
        ]
    )
    assert cfg.segmentation.eps == 2.5
    assert cfg.predictor.heuristic_dims == (0, 3)
    assert cfg.planner.target_return == 7.0 and isinstance(cfg.planner.target_return, float)
    assert cfg.policy.gpt.n_layer == 3
    assert cfg.returns.gpt.n_layer == 4  # untouched
    assert cfg.predictor.kind == "network"
    # later assignments win
    cfg2 = resolve_fit_config(assignments=["segmentation.eps=1", "segmentation.eps=2"])
    assert cfg2.segmentation.eps == 2.0


def test_presets() -> None:
    paper = resolve_fit_config("paper")
    assert paper == FitConfig()
    assert paper.segmentation.eps == 3.0
    assert paper.segmentation.min_uncertain == 20
    assert paper.segmentation.horizon == 100
    assert paper.returns.ensemble_size == 5
    assert paper.returns.discount == 0.95
    assert paper.planner.eta == 0.7
    assert paper.planner.max_history == 5
    tiny = resolve_fit_config("tiny")
    for part in (tiny.returns, tiny.policy, tiny.truncated):
        assert part.gpt.n_layer == PRESETS["tiny"]["returns"]["gpt"]["n_layer"]
        assert part.gpt.n_embd == 32
        assert part.train.steps == 600
    assert tiny.predictor.network_steps == 300
    # an assignment overrides the preset
    assert resolve_fit_config("tiny", assignments=["policy.train.steps=3"]).policy.train.steps == 3
    with pytest.raises(ConfigError, match="preset"):
        resolve_fit_config("huge")


def test_config_file_then_assignments_then_flags(tmp_path) -> None:
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"seed": 3, "segmentation": {"eps": 1.0, "horizon": 7}}))
    cfg = resolve_fit_config(config_file=path, assignments=["segmentation.eps=2"], seed=9)
    assert (cfg.seed, cfg.segmentation.eps, cfg.segmentation.horizon) == (9, 2.0, 7)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError):
        resolve_fit_config(config_file=bad)
    with pytest.raises(ConfigError):
        resolve_fit_config(config_file=tmp_path / "missing.json")


def test_to_dict_from_dict_round_trip() -> None:
    cfg = resolve_fit_config(
        "tiny",
        assignments=[
            "predictor.heuristic_dims=[1, 2]",
            "planner.target_return=3.5",
            "segmentation.kl=authors",
            "policy.span_as_token=true",
            "policy.past_actions=false",
            "method=dt",
        ],
    )
    d = to_dict(cfg)
    assert from_dict(FitConfig, d) == cfg
    # through JSON (tuples become lists, floats stay floats)
    assert from_dict(FitConfig, json.loads(json.dumps(d))) == cfg
    assert from_dict(FitConfig, json.loads(json.dumps(to_dict(FitConfig())))) == FitConfig()
    assert from_dict(PlannerConfig, {"target_return": None}).target_return is None


def test_merge_direct_validation() -> None:
    with pytest.raises(ConfigError, match="n_embd"):
        merge(GPTConfig(), {"n_embd": 10, "n_head": 4})
    assert merge(GPTConfig(), {"n_embd": 12, "n_head": 4}).n_embd == 12


@pytest.mark.parametrize(
    ("assignment", "key"),
    [
        ("segmentation.eps=NaN", "segmentation.eps"),
        ("policy.train.lr=NaN", "policy.train.lr"),
        ("planner.target_return=NaN", "planner.target_return"),
    ],
)
def test_nan_is_refused_by_name(assignment: str, key: str) -> None:
    """JSON's NaN parses, and NaN passes every range comparison: it used to be accepted."""
    with pytest.raises(ConfigError) as err:
        resolve_fit_config(assignments=[assignment])
    assert str(err.value).startswith(key)


def test_eta_must_be_below_one() -> None:
    """eta = 1 has an infinite normal quantile: the planner would hand the policy R^h = inf."""
    with pytest.raises(ConfigError) as err:
        resolve_fit_config(assignments=["planner.eta=1.0"])
    assert str(err.value).startswith("planner.eta")
    assert resolve_fit_config(assignments=["planner.eta=0.99"]).planner.eta == 0.99


def test_label_context_must_fit_the_learned_positions() -> None:
    """Labelling windows longer than the models' context used to fail only after training."""
    with pytest.raises(ConfigError) as err:
        resolve_fit_config(assignments=["returns.label_context=12"])
    assert str(err.value).startswith("returns.label_context")
    ok = resolve_fit_config(assignments=["returns.label_context=12", "returns.context=12"])
    assert ok.returns.label_context == 12
    shorter = resolve_fit_config(assignments=["returns.label_context=4"])
    assert shorter.returns.label_context == 4
    free = resolve_fit_config(
        assignments=["returns.label_context=12", "returns.gpt.position_encoding=none"]
    )
    assert free.returns.label_context == 12


def test_tiny_config_fixture(tiny_config) -> None:
    cfg = tiny_config("segmentation.horizon=5")
    for part in (cfg.returns, cfg.policy, cfg.truncated):
        assert part.train.steps == 20 and part.train.batch_size == 16
        assert part.gpt.n_embd == 32
    assert cfg.segmentation.horizon == 5 and cfg.device == "cpu"


def test_small_preset_resolves_and_validates() -> None:
    """`small` lies between tiny and paper on every trunk, and validates as a whole."""
    small, tiny, paper = (resolve_fit_config(p) for p in ("small", "tiny", "paper"))
    validate(small)
    for name in ("returns", "policy", "truncated"):
        s, t, p = (getattr(c, name) for c in (small, tiny, paper))
        assert t.gpt.n_embd < s.gpt.n_embd < p.gpt.n_embd
        assert t.gpt.n_layer < s.gpt.n_layer <= p.gpt.n_layer
        assert s.train.steps == 1000
    for name in ("marwil", "iql", "cql", "esper"):
        assert getattr(small, name).train.steps == 1000
    assert small.iql.train.lr == paper.iql.train.lr  # the baselines keep their papers' rates
