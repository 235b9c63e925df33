"""The default test run's time budget, in CPU seconds, so that `make test` stays under 15 minutes
on 2 cores as tests are added.

CPU time (this process's and its reaped children's), not wall time: CI shares its machine, and
a test's wall time there grows with the load of other jobs, its CPU time hardly at all. Two
budgets, checked only on the default selection (``-m 'not slow'``):

* ``TEST_BUDGET_S``: one test (setup, call and teardown). A test above it is to be made smaller
  or marked ``slow`` (and run explicitly with ``-m slow``);
* ``RUN_BUDGET_S``: the whole default run, when it covers every test file; on 2 cores its wall
  time is about half of it, plus start-up.

Over either, the run fails after the tests, naming the slowest ones; the summary lists them
either way.
"""

from __future__ import annotations

import resource
from typing import Any

import pytest

TEST_BUDGET_S = 40.0
RUN_BUDGET_S = 600.0
SHOWN = 12

_started: dict[str, float] = {}
_cpu_by_test: dict[str, float] = {}


def _cpu_seconds() -> float:
    own, children = (
        resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
    )
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _budgeted(config: pytest.Config) -> bool:
    return config.getoption("markexpr") == "not slow"


def _whole_run(config: pytest.Config) -> bool:
    return [str(a).rstrip("/") for a in config.args] == config.getini("testpaths")


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    _started[item.nodeid] = _cpu_seconds()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[Any]) -> Any:
    outcome = yield
    report = outcome.get_result()
    if report.when == "teardown" and item.nodeid in _started:
        # user_properties travel with the report to xdist's controller
        report.user_properties.append(("cpu_s", _cpu_seconds() - _started.pop(item.nodeid)))


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    for key, value in report.user_properties:
        if key == "cpu_s":
            _cpu_by_test[report.nodeid] = float(value)


def _problems(config: pytest.Config) -> list[str]:
    if not _budgeted(config) or hasattr(config, "workerinput"):  # xdist's controller decides
        return []
    problems = [
        f"{nodeid} took {cpu:.0f} CPU-s, over the {TEST_BUDGET_S:.0f} s a default test may: "
        "make it smaller or mark it slow"
        for nodeid, cpu in sorted(_cpu_by_test.items(), key=lambda kv: -kv[1])
        if cpu > TEST_BUDGET_S
    ]
    total = sum(_cpu_by_test.values())
    if _whole_run(config) and total > RUN_BUDGET_S:
        problems.append(
            f"the default tests took {total:.0f} CPU-s, over their budget of {RUN_BUDGET_S:.0f}: "
            "make the slowest smaller or mark them slow"
        )
    return problems


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    if not _cpu_by_test:
        return
    slowest = sorted(_cpu_by_test.items(), key=lambda kv: -kv[1])[:SHOWN]
    total = sum(_cpu_by_test.values())
    terminalreporter.section(f"CPU time: {total:.0f} s over {len(_cpu_by_test)} tests")
    for nodeid, cpu in slowest:
        terminalreporter.write_line(f"{cpu:7.1f} s  {nodeid}")
    for problem in _problems(config):
        terminalreporter.write_line(f"budget: {problem}", red=True)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if exitstatus == 0 and _problems(session.config):
        session.exitstatus = 1
