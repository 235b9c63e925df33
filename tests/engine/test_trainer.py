"""Training loop and checkpoints: round trips, determinism, resumption, refusing pickles."""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import pickle
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from unrest.config import GPTConfig, TrainConfig
from unrest.engine.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    load_model_document,
    load_tensors,
    load_weights,
    save_model,
    save_tensors,
)
from unrest.engine.inference import inference
from unrest.engine.trainer import (
    TIMED_STEPS,
    derived_steps,
    make_optimizer,
    train,
    warmup_scheduler,
)
from unrest.models.decision import DecisionSpec, DecisionTransformer
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer

GPT_DROPOUT = GPTConfig(n_layer=1, n_head=2, n_embd=16, dropout=0.1)


def make_return_model(seed: int = 0, k: int = 2) -> ReturnTransformer:
    torch.manual_seed(seed)
    return ReturnTransformer(
        ReturnModelSpec(
            obs_dim=3, act_dim=2, context=4, read_at="state", n_members=k, gpt=GPT_DROPOUT
        )
    )


def make_decision_model(seed: int = 0) -> DecisionTransformer:
    torch.manual_seed(seed)
    return DecisionTransformer(
        DecisionSpec(
            obs_dim=3,
            act_dim=2,
            discrete=False,
            context=4,
            condition="segmented",
            gpt=GPT_DROPOUT,
            horizon=5,
            use_global_return=True,
            return_bins=4,
            global_return_low=-1.0,
            global_return_high=1.0,
        )
    )


DATA = np.random.default_rng(0)
STATES = torch.from_numpy(DATA.normal(size=(40, 4, 3)).astype(np.float32))
ACTIONS = torch.from_numpy(DATA.uniform(-1, 1, size=(40, 4, 2)).astype(np.float32))
TARGETS = torch.from_numpy(DATA.normal(size=(40, 4)).astype(np.float32))


def return_loss_fn(model: ReturnTransformer):
    """Draws the batch with the given generator; dropout draws from torch's global RNG."""

    def loss_fn(rng: np.random.Generator) -> torch.Tensor:
        idx = torch.from_numpy(rng.integers(0, 40, size=8))
        weights = torch.from_numpy(rng.random((model.spec.n_members, 8, 4)) < 0.6).float()
        return model.loss(STATES[idx], ACTIONS[idx], TARGETS[idx], weights)

    return loss_fn


def train_cfg(**kw) -> TrainConfig:
    base = {
        "lr": 3e-3,
        "batch_size": 8,
        "warmup_steps": 4,
        "steps": 20,
        "checkpoint_every": 5,
        "log_every": 3,
    }
    base.update(kw)
    return TrainConfig(**base)


def run(model, work_dir: Path, seed: int = 0, **kw):
    cfg = kw.pop("cfg", train_cfg())
    return train(
        model,
        return_loss_fn(model),
        cfg,
        n_samples=40,
        work_dir=work_dir,
        name="m",
        seed=seed,
        progress=False,
        **kw,
    )


def assert_same_weights(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for name in sa:
        assert torch.equal(sa[name], sb[name]), name


def read_log(path: Path) -> list[list[str]]:
    with path.open() as f:
        return [row[:3] for row in csv.reader(f)]  # the seconds column varies


# ---------------------------------------------------------------------------------------------
# Saving and loading


@pytest.mark.parametrize("kind", ["return", "decision"])
def test_save_load_round_trip_gives_identical_outputs(tmp_path: Path, kind: str) -> None:
    model = make_return_model(0) if kind == "return" else make_decision_model(0)
    with torch.no_grad():  # move away from the initialisation, so a fresh init cannot match
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    save_model(tmp_path, "model", model, asdict(model.spec), extra={"note": 1})
    fresh = make_return_model(1) if kind == "return" else make_decision_model(1)
    g = torch.Generator().manual_seed(0)
    states, actions = torch.randn(3, 4, 3, generator=g), torch.rand(3, 4, 2, generator=g)

    def outputs(m):
        with inference(m):
            if kind == "return":
                return torch.cat(m(states, actions))
            spans = torch.tensor([[0, 3, 2, 1]] * 3)
            return m(
                states,
                actions,
                returns=torch.ones(3, 4),
                spans=spans,
                global_returns=torch.zeros(3, 4),
            )

    assert not torch.equal(outputs(model), outputs(fresh))
    load_weights(tmp_path, "model", fresh)
    assert torch.equal(outputs(model), outputs(fresh))
    assert_same_weights(model, fresh)
    doc = load_model_document(tmp_path, "model")
    assert doc["format_version"] == FORMAT_VERSION
    assert doc["extra"] == {"note": 1}
    assert doc["spec"]["obs_dim"] == 3
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary files left behind


def test_load_weights_refuses_a_mismatched_spec(tmp_path: Path) -> None:
    model = make_return_model(0, k=2)
    save_model(tmp_path, "model", model, asdict(model.spec))
    with pytest.raises(CheckpointError):
        load_weights(tmp_path, "model", make_return_model(0, k=3))
    with pytest.raises(CheckpointError):
        load_weights(tmp_path, "missing", model)


def test_model_document_refuses_other_versions(tmp_path: Path) -> None:
    (tmp_path / "m.json").write_text(json.dumps({"format_version": FORMAT_VERSION + 1}))
    with pytest.raises(CheckpointError):
        load_model_document(tmp_path, "m")
    (tmp_path / "m.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError):
        load_model_document(tmp_path, "m")
    (tmp_path / "m.json").write_text("{broken")
    with pytest.raises(CheckpointError):
        load_model_document(tmp_path, "m")


class _Payload:
    """Unpickling this creates ``target``: proof that a loader ran the payload."""

    def __init__(self, target: Path) -> None:
        self.target = target

    def __reduce__(self):
        return (open, (str(self.target), "w"))


def test_load_tensors_refuses_pickles_without_running_them(tmp_path: Path) -> None:
    # the payload is live: unpickling it does create its file
    probe = tmp_path / "probe_ran"
    pickle.loads(pickle.dumps(_Payload(probe))).close()
    assert probe.exists()

    sentinel = tmp_path / "payload_ran"
    for protocol in (0, 2, pickle.HIGHEST_PROTOCOL):
        path = tmp_path / f"weights_p{protocol}.safetensors"
        path.write_bytes(pickle.dumps({"w": _Payload(sentinel)}, protocol=protocol))
        with pytest.raises(CheckpointError):
            load_tensors(path)
        assert not sentinel.exists()

    torch_file = tmp_path / "weights_torch.safetensors"
    buffer = io.BytesIO()
    torch.save({"w": torch.zeros(2), "payload": _Payload(sentinel)}, buffer)
    torch_file.write_bytes(buffer.getvalue())
    with pytest.raises(CheckpointError, match=r"torch\.save"):
        load_tensors(torch_file)
    assert not sentinel.exists()

    # the same through the model loader
    model = make_return_model()
    save_model(tmp_path, "model", model, asdict(model.spec))
    (tmp_path / "model.safetensors").write_bytes(pickle.dumps(_Payload(sentinel)))
    with pytest.raises(CheckpointError):
        load_weights(tmp_path, "model", model)
    assert not sentinel.exists()


def test_load_tensors_refuses_other_garbage(tmp_path: Path) -> None:
    good = tmp_path / "good.safetensors"
    save_tensors(good, {"a": torch.arange(6.0).reshape(2, 3)})
    assert torch.equal(load_tensors(good)["a"], torch.arange(6.0).reshape(2, 3))
    data = good.read_bytes()
    cases = {
        "empty": b"",
        "short": b"\x01\x02",
        "truncated": data[: len(data) - 5],
        "bad_json_header": (20).to_bytes(8, "little") + b"{" + b"x" * 30,
    }
    for name, blob in cases.items():
        path = tmp_path / f"{name}.safetensors"
        path.write_bytes(blob)
        with pytest.raises(CheckpointError):
            load_tensors(path)
    with pytest.raises(CheckpointError):
        load_tensors(tmp_path / "absent.safetensors")


# ---------------------------------------------------------------------------------------------
# Determinism and resumption


def test_same_seed_gives_identical_weights(tmp_path: Path) -> None:
    a, b, c = make_return_model(0), make_return_model(0), make_return_model(0)
    initial = {k: v.clone() for k, v in a.state_dict().items()}
    ra = run(a, tmp_path / "a", seed=5)
    run(b, tmp_path / "b", seed=5)
    run(c, tmp_path / "c", seed=6)
    assert ra.steps == 20 and ra.resumed_from == 0 and math.isfinite(ra.final_loss)
    assert_same_weights(a, b)
    assert any(not torch.equal(a.state_dict()[k], c.state_dict()[k]) for k in initial)
    assert all(not torch.equal(a.state_dict()[k], initial[k]) for k in initial)
    assert read_log(tmp_path / "a" / "logs" / "m.csv") == read_log(
        tmp_path / "b" / "logs" / "m.csv"
    )


def test_interrupted_and_resumed_run_is_bit_identical(tmp_path: Path) -> None:
    reference = make_return_model(0)
    run(reference, tmp_path / "ref", seed=3)

    work = tmp_path / "resumed"
    first = make_return_model(0)
    r1 = run(first, work, seed=3, stop_after=7)
    assert (r1.steps, r1.resumed_from) == (7, 0)
    pointer = json.loads((work / "checkpoints" / "m" / "latest.json").read_text())
    assert pointer["step"] == 7
    # a fresh process: another initialisation, which the checkpoint must override
    second = make_return_model(42)
    r2 = run(second, work, seed=3, stop_after=6)
    assert (r2.steps, r2.resumed_from) == (13, 7)
    third = make_return_model(43)
    r3 = run(third, work, seed=3)
    assert (r3.steps, r3.resumed_from) == (20, 13)
    assert_same_weights(reference, third)
    # the log is the uninterrupted one: rows past a checkpoint were trimmed, none repeated
    assert read_log(work / "logs" / "m.csv") == read_log(tmp_path / "ref" / "logs" / "m.csv")
    # only the latest checkpoint directory is kept (the last periodic one, at step 15)
    assert [p.name for p in (work / "checkpoints" / "m").glob("step_*")] == ["step_00000015"]


def test_resume_ignores_a_torn_checkpoint_directory(tmp_path: Path) -> None:
    reference = make_return_model(0)
    run(reference, tmp_path / "ref", seed=3)
    work = tmp_path / "w"
    run(make_return_model(0), work, seed=3, stop_after=5)
    torn = work / "checkpoints" / "m" / "step_00000009"
    torn.mkdir()
    (torn / "model.safetensors").write_bytes(b"half a file")
    resumed = make_return_model(1)
    assert run(resumed, work, seed=3).resumed_from == 5
    assert_same_weights(reference, resumed)


def test_decision_model_resume_is_bit_identical(tmp_path: Path) -> None:
    def loss_for(model: DecisionTransformer):
        def loss_fn(rng: np.random.Generator) -> torch.Tensor:
            idx = torch.from_numpy(rng.integers(0, 40, size=8))
            spans = torch.from_numpy(rng.integers(0, 6, size=(8, 4)))
            pred = model(
                STATES[idx],
                ACTIONS[idx],
                returns=TARGETS[idx],
                spans=spans,
                global_returns=TARGETS[idx],
            )
            return model.loss(pred, ACTIONS[idx], torch.ones(8, 4))

        return loss_fn

    cfg = train_cfg(steps=12)
    ref = make_decision_model(0)
    train(
        ref,
        loss_for(ref),
        cfg,
        n_samples=40,
        work_dir=tmp_path / "r",
        name="p",
        seed=1,
        progress=False,
    )
    a = make_decision_model(0)
    train(
        a,
        loss_for(a),
        cfg,
        n_samples=40,
        work_dir=tmp_path / "w",
        name="p",
        seed=1,
        progress=False,
        stop_after=4,
    )
    b = make_decision_model(9)
    train(
        b, loss_for(b), cfg, n_samples=40, work_dir=tmp_path / "w", name="p", seed=1, progress=False
    )
    assert_same_weights(ref, b)


def test_a_pickled_step_checkpoint_is_refused(tmp_path: Path) -> None:
    work = tmp_path / "w"
    run(make_return_model(0), work, seed=3, stop_after=5)
    sentinel = tmp_path / "payload_ran"
    model_file = work / "checkpoints" / "m" / "step_00000005" / "model.safetensors"
    model_file.write_bytes(pickle.dumps(_Payload(sentinel)))
    with pytest.raises(CheckpointError):
        run(make_return_model(0), work, seed=3)
    assert not sentinel.exists()


def test_non_finite_loss_stops_training(tmp_path: Path) -> None:
    model = make_return_model(0)

    def loss_fn(rng: np.random.Generator) -> torch.Tensor:
        return sum(p.sum() for p in model.parameters()) * float("nan")

    with pytest.raises(FloatingPointError):
        train(
            model,
            loss_fn,
            train_cfg(),
            n_samples=40,
            work_dir=tmp_path,
            name="m",
            seed=0,
            progress=False,
        )


# ---------------------------------------------------------------------------------------------
# Warm-up and the epoch rule


def test_warmup_scheduler_drives_the_optimizer() -> None:
    p = torch.nn.Parameter(torch.zeros(3))
    opt = torch.optim.AdamW([p], lr=0.1)
    sched = warmup_scheduler(opt, 4)
    seen = []
    for _ in range(7):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    np.testing.assert_allclose(seen, [0.025, 0.05, 0.075, 0.1, 0.1, 0.1, 0.1])
    opt2 = torch.optim.AdamW([p], lr=0.1)
    sched2 = warmup_scheduler(opt2, 0)
    assert opt2.param_groups[0]["lr"] == 0.1
    opt2.step()
    sched2.step()
    assert opt2.param_groups[0]["lr"] == 0.1


def test_warmup_is_applied_inside_train(tmp_path: Path) -> None:
    """Adam's first update moves every weight by about lr: the warm-up must shrink it."""

    def first_step_size(warmup: int, work: Path) -> float:
        model = make_return_model(0)
        before = [p.detach().clone() for p in model.parameters()]
        cfg = train_cfg(lr=1e-2, steps=1, warmup_steps=warmup, grad_clip=0.0)
        run(model, work, cfg=cfg)
        return max(
            (p.detach() - b).abs().max().item()
            for p, b in zip(model.parameters(), before, strict=True)
        )

    assert first_step_size(0, tmp_path / "a") == pytest.approx(1e-2, rel=0.02)
    assert first_step_size(10, tmp_path / "b") == pytest.approx(1e-3, rel=0.02)
    # and the lr logged over the first steps rises to the base lr
    model = make_return_model(0)
    run(model, tmp_path / "c", cfg=train_cfg(lr=1e-2, warmup_steps=8, log_every=1, steps=10))
    rows = read_log(tmp_path / "c" / "logs" / "m.csv")[1:]
    lrs = [float(r[2]) for r in rows]
    np.testing.assert_allclose(lrs, [1e-2 * min(1.0, (d + 1) / 8) for d in range(1, 11)])


def test_derived_steps_epoch_rule() -> None:
    for n, n_ref, batch in ((50_000, 50.0, 256), (1234, 200.0, 64), (10**7, 1.0, 256)):
        cfg = TrainConfig(n_ref=n_ref, batch_size=batch, max_steps=0)
        epochs = max(1, int(1e6 / n * n_ref))
        assert derived_steps(cfg, n) == epochs * math.ceil(n / batch)
    # the paper's own example: 1e6 / 50_000 * 50 = 1000 epochs of ceil(50000 / 256) = 196 steps
    assert derived_steps(TrainConfig(n_ref=50.0, batch_size=256), 50_000) == 196_000
    # at least one epoch, even on a huge dataset
    assert derived_steps(TrainConfig(n_ref=1.0, batch_size=100, max_steps=0), 10**8) == 10**6
    # the rule grows as the data shrinks: capped by default (3,368 transitions, the returns
    # stage of the paper preset: 207,830 steps uncapped)
    assert derived_steps(TrainConfig(max_steps=0), 3368) == 207_830
    assert derived_steps(TrainConfig(), 3368) == 200_000
    assert derived_steps(TrainConfig(steps=17, max_steps=5), 1000) == 17  # steps override
    assert derived_steps(TrainConfig(max_steps=500), 1000) == 500  # cap
    assert derived_steps(TrainConfig(max_steps=10**12, n_ref=1.0, batch_size=10), 10**6) == 10**5


def test_make_optimizer_decays_matrices_only() -> None:
    model = make_return_model(0)
    opt = make_optimizer(model, TrainConfig(weight_decay=0.1))
    decay, no_decay = opt.param_groups
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    assert all(p.dim() >= 2 for p in decay["params"])
    assert all(p.dim() < 2 for p in no_decay["params"])
    n_params = len(list(model.parameters()))
    assert len(decay["params"]) + len(no_decay["params"]) == n_params


def test_inference_guard_restores_mode_and_disables_dropout() -> None:
    model = make_return_model(0)
    model.train()
    x = STATES[:4], ACTIONS[:4]
    with inference(model):
        assert not model.training
        assert not torch.is_grad_enabled()
        a, b = model(*x)[0], model(*x)[0]
        assert torch.equal(a, b)  # no dropout noise
    assert model.training and torch.is_grad_enabled()
    model.eval()
    with inference(model):
        pass
    assert not model.training


def test_the_time_left_is_estimated_after_the_first_steps(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    slow = return_loss_fn(make_return_model())

    def loss_fn(rng: np.random.Generator) -> torch.Tensor:
        time.sleep(0.01)
        return slow(rng)

    model = make_return_model()
    with caplog.at_level(logging.INFO, logger="unrest"):
        train(
            model, loss_fn, train_cfg(steps=10**6), n_samples=40, work_dir=tmp_path, name="m",
            seed=0, progress=False, stop_after=TIMED_STEPS + 1,
        )  # fmt: skip
    (record,) = [r for r in caplog.records if "steps left" in r.getMessage()]
    assert record.levelno == logging.WARNING and "over an hour" in record.getMessage()
