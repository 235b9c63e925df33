"""Interrupted training: kill -9 at many points, resume, and end bit-identical on CPU."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from unrest.data.io import save_dataset
from unrest.engine.checkpoint import load_tensors
from unrest.pipeline.collect import expert_dataset

FIT_ARGS = [
    "fit", "--method", "unrest", "--preset", "tiny", "--steps", "60", "--quiet",
    "--set", "returns.train.checkpoint_every=5", "--set", "policy.train.checkpoint_every=5",
    "--set", "truncated.train.checkpoint_every=5", "--set", "segmentation.eps_quantile=0.9",
    "--set", "segmentation.horizon=10", "--set", "segmentation.min_uncertain=3",
    "--device", "cpu",
]  # fmt: skip

# The child runs the real CLI. With KILL_AT_WRITE=n it SIGKILLs itself halfway through its
# n-th safetensors write, to interrupt a checkpoint exactly while it is being written.
CHILD = """
import os, signal, sys
n = int(os.environ.get("KILL_AT_WRITE", "0"))
if n:
    import safetensors.torch as st
    import unrest.engine.checkpoint as ck
    calls = [0]
    real = st.save_file
    def save_file(tensors, filename, *a, **k):
        calls[0] += 1
        if calls[0] == n:
            real(tensors, filename, *a, **k)
            size = os.path.getsize(filename)
            with open(filename, "r+b") as f:
                f.truncate(size // 2)
            os.kill(os.getpid(), signal.SIGKILL)
        return real(tensors, filename, *a, **k)
    ck.save_file = save_file
from unrest.cli import app
app(sys.argv[1:], standalone_mode=True)
"""


def child(data: Path, run: Path, kill_at_write: int = 0) -> subprocess.Popen[bytes]:
    env = {**os.environ, "KILL_AT_WRITE": str(kill_at_write), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, *FIT_ARGS, "--data", str(data), "--out", str(run)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def assert_nothing_corrupt(run: Path) -> None:
    """Every checkpoint a pointer names, and every finished model, loads."""
    for pointer in run.glob("*/checkpoints/*/latest.json"):
        target = pointer.parent / json.loads(pointer.read_text())["dir"]
        for name in ("model.safetensors", "optimizer.safetensors"):
            load_tensors(target / name)
        json.loads((target / "state.json").read_text())
    for doc in run.glob("*/*.json"):
        weights = doc.with_suffix(".safetensors")
        if weights.exists() and doc.name not in ("config.json", "done.json"):
            load_tensors(weights)


def progress_marks(run: Path) -> set[str]:
    marks = {f"{p}:{p.read_text()}" for p in run.glob("*/checkpoints/*/latest.json") if p.is_file()}
    return marks | {str(p) for p in run.glob("*/done.json")}


def wait_for_progress(run: Path, proc: subprocess.Popen[bytes], events: int) -> None:
    """Return after ``events`` new checkpoints or finished stages, or when ``proc`` exits."""
    seen = progress_marks(run)
    deadline = time.monotonic() + 120
    while events > 0 and proc.poll() is None and time.monotonic() < deadline:
        now = progress_marks(run)
        events -= len(now - seen)
        seen = now
        time.sleep(0.01)


def final_weights(run: Path) -> dict[str, torch.Tensor]:
    out = {}
    for path in sorted(run.glob("*/*.safetensors")):
        for key, value in load_tensors(path).items():
            out[f"{path.parent.name}/{path.stem}/{key}"] = value
    return out


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "toy.npz"
    save_dataset(expert_dataset("unrest/ToyDriving-v0", 10, seed=3, progress=False), path)
    return path


@pytest.mark.slow  # eleven fits of one run, each killed: minutes of CPU
def test_kill_minus_nine_anywhere_then_resume_is_bit_identical(data: Path, tmp_path: Path) -> None:
    reference = tmp_path / "reference"
    proc = child(data, reference)
    assert proc.wait(timeout=300) == 0, proc.stderr.read() if proc.stderr else ""

    run = tmp_path / "interrupted"
    rng = np.random.default_rng(0)
    kills = 0
    # Kills inside a checkpoint write: the n-th safetensors write is torn, then SIGKILL.
    for n in (1, 4, 9):
        proc = child(data, run, kill_at_write=n)
        assert proc.wait(timeout=300) == -signal.SIGKILL
        kills += 1
        assert_nothing_corrupt(run)
    # Kills at random moments: after a random number of progress events (a checkpoint or a
    # finished stage), plus a random delay, so they land all over the run, between and during
    # steps, saves and stage hand-overs. Then a last run finishes the job.
    while kills < 10:
        proc = child(data, run)
        wait_for_progress(run, proc, events=int(rng.integers(1, 4)))
        time.sleep(float(rng.uniform(0.0, 0.15)))
        if proc.poll() is not None:
            break
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        kills += 1
        assert_nothing_corrupt(run)
    proc = child(data, run)
    assert proc.wait(timeout=300) == 0, proc.stderr.read() if proc.stderr else ""
    assert kills >= 10
    assert all(
        (run / s / "done.json").is_file()
        for s in ("returns", "uncertainty", "policy", "truncated", "predictor")
    )
    got, want = final_weights(run), final_weights(reference)
    assert got.keys() == want.keys()
    for key in want:
        assert torch.equal(got[key], want[key]), key
    labels = np.load(run / "uncertainty" / "labels.npz")["u"]
    ref_labels = np.load(reference / "uncertainty" / "labels.npz")["u"]
    assert np.array_equal(labels, ref_labels)
