"""The thread policy: its precedence, the cores a process gets, and the CLI's --threads."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from tests.conftest import BOX_SPEC
from unrest import threads
from unrest.cli import app
from unrest.config import resolve_fit_config
from unrest.data.episode import EpisodeDataset
from unrest.data.io import save_dataset
from unrest.models.decision import DecisionSpec, DecisionTransformer
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer
from unrest.threads import (
    MAX_THREADS,
    SMALL_WORK,
    apply_thread_policy,
    available_cores,
    cgroup_cpu_limit,
    choose_threads,
    idle_cores,
    training_work,
)

LARGE = SMALL_WORK * 10
ENV = {"UNREST_THREADS": "3", "OMP_NUM_THREADS": "5"}


@pytest.fixture(autouse=True)
def _fresh_policy(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Each test starts with no standing request and leaves the suite on one thread."""
    monkeypatch.setattr(threads, "_state", threads._State())
    yield
    torch.set_num_threads(1)


def test_a_request_beats_the_environment_which_beats_the_policy() -> None:
    assert choose_threads(LARGE, requested=2, environ=ENV, cores=8, idle=8).threads == 2
    assert choose_threads(LARGE, environ=ENV, cores=8, idle=8).threads == 3
    assert choose_threads(LARGE, environ={**ENV, "UNREST_THREADS": "0"}, cores=8).threads == 5
    assert choose_threads(LARGE, environ={"OMP_NUM_THREADS": "4,2"}, cores=8).threads == 4
    policy = choose_threads(LARGE, environ={}, cores=8, idle=8)
    assert (policy.threads, policy.reason) == (
        8,
        "large model, 8 cores, 8.0 idle",
    )
    # a request, even of 1, wins over small work; "default" leaves torch's count
    assert choose_threads(1.0, requested=6, environ={}, cores=8).threads == 6
    default = choose_threads(environ={"UNREST_THREADS": "default"})
    assert default.threads == threads._TORCH_DEFAULT_THREADS
    assert choose_threads(requested=threads.TORCH_DEFAULT).threads == default.threads


@pytest.mark.parametrize("value", ["two", "-3", "1.5"])
def test_a_bad_thread_count_is_refused(value: str) -> None:
    with pytest.raises(ValueError, match="UNREST_THREADS"):
        choose_threads(environ={"UNREST_THREADS": value})
    with pytest.raises(ValueError, match="expected a count"):
        choose_threads(requested=-2)


def test_small_work_and_one_core_get_one_thread() -> None:
    small = choose_threads(SMALL_WORK / 2, environ={}, cores=8, idle=8)
    assert str(small) == "threads: 1 (small model, 8 cores)"
    assert choose_threads(LARGE, environ={}, cores=1, idle=8).threads == 1
    assert choose_threads(LARGE, environ={}, cores=64, idle=64).threads == MAX_THREADS


def test_the_threshold_splits_the_tiny_preset_from_the_paper_sizes() -> None:
    tiny, paper = resolve_fit_config("tiny"), resolve_fit_config("paper")
    ensembles = torch.nn.ModuleList(
        ReturnTransformer(
            ReturnModelSpec(
                40, 2, tiny.returns.context, "state", tiny.returns.ensemble_size, tiny.returns.gpt
            )
        )
        for _ in range(2)
    )
    policy = DecisionTransformer(
        DecisionSpec(40, 2, False, paper.policy.context, "segmented", paper.policy.gpt)
    )
    assert training_work(ensembles, tiny.returns.train.batch_size) < SMALL_WORK
    assert training_work(policy, paper.policy.train.batch_size) > SMALL_WORK
    assert training_work(torch.nn.Linear(10, 10), 64) == 110 * 64


def test_other_processes_load_means_fewer_threads(monkeypatch: pytest.MonkeyPatch) -> None:
    assert choose_threads(LARGE, environ={}, cores=2, idle=0.2).threads == 1
    assert choose_threads(LARGE, environ={}, cores=2, idle=1.2).threads == 1
    assert choose_threads(LARGE, environ={}, cores=2, idle=1.6).threads == 2
    # the load is spread over the machine's CPUs: 2 of 2 busy, or half of 64 on 2 of them
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert idle_cores(load=2.0) == 0.0
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    assert idle_cores(load=32.0) == 1.0


def test_this_process_own_threads_are_not_other_load(monkeypatch: pytest.MonkeyPatch) -> None:
    # 2 cores busy for 10 minutes by this process: all of the load average of 2.0 is its own
    monkeypatch.setattr(threads, "_others_busy", lambda: None)  # no /proc/stat: the fallback
    cpu = [0.0]
    monkeypatch.setattr(threads, "_cpu_seconds", lambda: cpu[0])
    monkeypatch.setattr(threads, "_state", threads._State(wall=threads.time.monotonic() - 600))
    cpu[0] = 1200.0
    monkeypatch.setattr(os, "getloadavg", lambda: (2.0, 2.0, 2.0))
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert idle_cores() == pytest.approx(2.0, abs=0.01)


def write_cgroup(root: Path, rel: str, name: str, text: str) -> None:
    (root / rel).mkdir(parents=True, exist_ok=True)
    (root / rel / name).write_text(text)


def test_cgroup_quotas_are_read_up_the_hierarchy(tmp_path: Path) -> None:
    own = tmp_path / "self_cgroup"
    own.write_text("0::/\n")
    assert cgroup_cpu_limit(tmp_path, own) is None
    write_cgroup(tmp_path, "", "cpu.max", "max 100000\n")
    assert cgroup_cpu_limit(tmp_path, own) is None
    write_cgroup(tmp_path, "", "cpu.max", "150000 100000\n")
    assert cgroup_cpu_limit(tmp_path, own) == 1.5
    # v2, nested: the tightest quota from the process's cgroup up to the root counts
    own.write_text("0::/job/step\n")
    write_cgroup(tmp_path, "", "cpu.max", "max 100000\n")
    write_cgroup(tmp_path, "job", "cpu.max", "300000 100000\n")
    write_cgroup(tmp_path, "job/step", "cpu.max", "max 100000\n")
    assert cgroup_cpu_limit(tmp_path, own) == 3.0
    # v1: the cpu controller's cfs quota; -1 is no quota
    v1 = tmp_path / "v1"
    own.write_text("4:cpu,cpuacct:/job\n3:memory:/job\n")
    write_cgroup(v1, "cpu,cpuacct", "cpu.cfs_quota_us", "-1\n")
    write_cgroup(v1, "cpu,cpuacct", "cpu.cfs_period_us", "100000\n")
    assert cgroup_cpu_limit(v1, own) is None
    write_cgroup(v1, "cpu,cpuacct/job", "cpu.cfs_quota_us", "250000\n")
    write_cgroup(v1, "cpu,cpuacct/job", "cpu.cfs_period_us", "100000\n")
    assert cgroup_cpu_limit(v1, own) == 2.5
    assert cgroup_cpu_limit(tmp_path / "missing", tmp_path / "missing_file") is None


def test_available_cores_is_the_affinity_bounded_by_the_quota(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    own = tmp_path / "self_cgroup"
    own.write_text("0::/\n")
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    assert available_cores(tmp_path, own) == 4
    write_cgroup(tmp_path, "", "cpu.max", "800000 100000\n")
    assert available_cores(tmp_path, own) == 4
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3})
    assert available_cores(tmp_path, own) == 1
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    write_cgroup(tmp_path, "", "cpu.max", "250000 100000\n")
    assert available_cores(tmp_path, own) == 2
    write_cgroup(tmp_path, "", "cpu.max", "50000 100000\n")
    assert available_cores(tmp_path, own) == 1


def test_a_request_stands_and_the_choice_is_logged_once(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.delenv("UNREST_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with caplog.at_level(logging.INFO, logger="unrest.threads"):
        assert apply_thread_policy(requested=2).threads == 2
        assert torch.get_num_threads() == 2
        assert apply_thread_policy(LARGE).threads == 2  # the request holds
        assert apply_thread_policy(1.0, requested=0).threads == 1  # the policy again
    assert torch.get_num_threads() == 1
    infos = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert len(infos) == 2 and infos[0] == "threads: 2 (requested)"
    assert infos[1].startswith("threads: 1 (small model, ")


@pytest.fixture
def tiny_data(tmp_path: Path, make_dataset: Callable[..., EpisodeDataset]) -> Path:
    return save_dataset(make_dataset(0, [5, 7], obs_dim=3, spec=BOX_SPEC), tmp_path / "d.npz")


def test_the_cli_applies_threads_before_the_command(
    tiny_data: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["--threads", "2", "info", "--data", str(tiny_data)])
    assert result.exit_code == 0, result.output
    assert torch.get_num_threads() == 2
    result = runner.invoke(app, ["info", "--data", str(tiny_data)])  # UNREST_THREADS=1 (conftest)
    assert result.exit_code == 0, result.output
    assert torch.get_num_threads() == 1
    monkeypatch.setenv("UNREST_THREADS", "lots")
    result = runner.invoke(app, ["info", "--data", str(tiny_data)])
    assert result.exit_code == 2
    assert "error: UNREST_THREADS='lots'" in result.output


def stat_line(busy: int, idle: int) -> str:
    """A ``/proc/stat`` head with ``busy`` ticks of user time and ``idle`` of idle time."""
    return f"cpu  {busy} 0 0 {idle} 0 0 0 0 0 0\ncpu0 0 0 0 0 0 0 0 0 0 0\n"


def test_the_proc_stat_sample_counts_other_processes_now(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # 2 CPUs; over the sample the machine's ticks are 3 busy for every 1 idle: 1.5 CPUs busy.
    stat = tmp_path / "stat"
    ticks = [1000, 1000]  # busy, idle
    stat.write_text(stat_line(*ticks))
    own = [0.0]

    def sleep(seconds: float) -> None:
        ticks[0], ticks[1] = ticks[0] + 75, ticks[1] + 25
        stat.write_text(stat_line(*ticks))
        own[0] += own_use * seconds  # this process's threads during the sample

    monkeypatch.setattr(threads.time, "sleep", sleep)
    monkeypatch.setattr(threads, "_cpu_seconds", lambda: own[0])
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    own_use = 0.0
    assert threads._others_busy(0.25, stat) == pytest.approx(1.5)
    own_use = 0.5  # half a CPU of it was this process: others kept 1.0 busy
    assert threads._others_busy(0.25, stat) == pytest.approx(1.0)
    assert threads._others_busy(0.25, tmp_path / "missing") is None


def test_a_job_that_just_ended_does_not_count_against_an_idle_machine(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The load average still holds a minute-old demo (1.9 of 2 CPUs); the sample finds them idle.
    monkeypatch.setattr(os, "getloadavg", lambda: (1.9, 1.0, 0.5))
    monkeypatch.setattr(threads, "_others_busy", lambda: 0.0)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert idle_cores() == 2.0
    assert choose_threads(LARGE, environ={}, cores=2).threads == 2
