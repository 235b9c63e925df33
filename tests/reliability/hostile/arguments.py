"""Absurd arguments: numeric flags out of range or not numbers, unknown names, bad JSON."""

from __future__ import annotations

from tests.reliability.hostile.kit import (
    COLLECT_ONE,
    ENV,
    EVAL_EXPERT,
    EVAL_RUN,
    FIT,
    Case,
    _nothing,
    _with_data,
    _with_run,
)

NUMERIC: dict[str, tuple[str, ...]] = {
    "collect --episodes": ("collect", "--env", ENV, "--out", "c.npz", "--quiet", "--episodes"),
    "collect --workers": (
        "collect",
        "--env",
        ENV,
        "--out",
        "c.npz",
        "--episodes",
        "1",
        "--workers",
    ),
    "collect --seed": ("collect", "--env", ENV, "--out", "c.npz", "--episodes", "1", "--seed"),
    "evaluate --episodes": (*EVAL_EXPERT, "--out", "ev.jsonl", "--episodes"),
    "evaluate --n-envs": (*EVAL_EXPERT, "--out", "ev.jsonl", "--episodes", "1", "--n-envs"),
    "evaluate --episode-timeout": (
        *EVAL_EXPERT,
        "--out",
        "ev.jsonl",
        "--episodes",
        "1",
        "--episode-timeout",
    ),
    "fit --steps": (
        "fit",
        "--data",
        "data.npz",
        "--out",
        "new",
        "--method",
        "dt",
        "--preset",
        "tiny",
        "--steps",
    ),
    "fit --nproc": (*FIT, "--data", "data.npz", "--out", "new", "--nproc"),
}
BAD_NUMBERS = ("-1", "0", "nan", "ten", "1e400", "99999999999999999999999")
# Not probed in-process: accepted, a huge process or env count would fork or allocate without
# bound and take the probe down with it.
UNSAFE = {"collect --workers", "evaluate --n-envs", "fit --nproc"}

SET_BAD = (
    "policy.train.steps",
    "=3",
    "nope.key=1",
    'policy.train.steps="many"',
    "policy.train.steps=-5",
    "policy.train.lr=NaN",
    "policy.hidden=[0]",
    "policy.train.batch_size=0",
    "policy={",
    "policy.train.steps=1e400",
)
ENV_KWARGS_BAD = ("{", "[]", "null", '"x"', '{"no_such_kwarg": 1}', "{'single': 'quotes'}")


def arguments() -> list[Case]:
    cases = []
    for flag, argv in NUMERIC.items():
        for value in BAD_NUMBERS:
            if (flag == "collect --seed" and value == "0") or (flag in UNSAFE and len(value) > 9):
                continue  # seed 0 is the default, not absurd
            cases.append(Case("argument", f"{flag} {value}", _with_data, (*argv, value)))
    for value in SET_BAD:
        cases.append(
            Case(
                "argument",
                f"fit --set {value}",
                _with_data,
                (*FIT, "--data", "data.npz", "--out", "new", "--set", value),
            )
        )
    for value in ("guided=maybe", "eta=-3", "nope=1", "eta"):
        cases.append(
            Case("argument", f"evaluate --set {value}", _with_run, (*EVAL_RUN, "--set", value))
        )
    for value in ENV_KWARGS_BAD:
        cases.append(
            Case(
                "argument",
                f"collect --env-kwargs {value}",
                _nothing,
                (*COLLECT_ONE, "c.npz", "--env-kwargs", value),
            )
        )
        cases.append(
            Case(
                "argument",
                f"evaluate --env-kwargs {value}",
                _nothing,
                (*EVAL_EXPERT, "--episodes", "1", "--out", "ev.jsonl", "--env-kwargs", value),
            )
        )
    for flag, value in (
        ("--method", "nope"),
        ("--preset", "huge"),
        ("--device", "tpu:9"),
        ("--config", "missing.json"),
    ):
        cases.append(
            Case(
                "argument",
                f"fit {flag} {value}",
                _with_data,
                (*NUMERIC["fit --steps"], "1", flag, value),
            )
        )
    cases.append(
        Case(
            "argument",
            "fit --config of a list",
            lambda d, b: (_with_data(d, b), (d / "c.json").write_text("[]")),
            (*FIT, "--data", "data.npz", "--out", "new", "--config", "c.json"),
        )
    )
    for env in ("NoSuchEnv-v0", "unrest/ToyDriving-v99", "", "CartPole-v1"):
        cases.append(
            Case(
                "argument",
                f"collect --env {env!r}",
                _nothing,
                ("collect", "--env", env, "--episodes", "1", "--out", "c.npz"),
            )
        )
    cases.append(
        Case(
            "argument",
            "evaluate --policy nope",
            _nothing,
            ("evaluate", "--policy", "nope", "--env", ENV, "--out", "ev.jsonl"),
        )
    )
    cases.append(
        Case(
            "argument",
            "evaluate --env of another obs space",
            _with_run,
            (
                "evaluate",
                "--run",
                "run",
                "--env",
                "CartPole-v1",
                "--episodes",
                "1",
                "--out",
                "ev.jsonl",
            ),
        )
    )
    cases.append(
        Case("argument", "report --seeds x", _with_run, ("report", "run", "--seeds", "x,y"))
    )
    return cases
