"""Shared fixtures: the real data beside the repo (skipped where absent) and a quiet torch."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("DIREG_SHARED_DATA", REPO.parent / "shared" / "data"))

# CI has 2 cores; one intra-op thread keeps parallel test processes from oversubscribing.
torch.set_num_threads(1)


@pytest.fixture
def shared_data() -> Path:
    """Path of ../shared/data; the test is skipped where it is absent (fresh clone elsewhere)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent (set DIREG_SHARED_DATA)")
    return SHARED_DATA


@pytest.fixture
def forwarded(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The number of clouds in each network forward the Registrar runs, as they happen."""
    import direg_core.registrar as registrar_module

    seen: list[int] = []
    real = registrar_module.extract_features

    def counting(model, clouds, device):
        seen.append(len(clouds))
        return real(model, clouds, device)

    monkeypatch.setattr(registrar_module, "extract_features", counting)
    return seen


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """ROS tests go over real DDS between processes on a loaded 2-core machine; discovery and
    process start-up timing there is not under the test's control, so each gets two reruns
    (shown as R in the report) rather than failing CI on a late discovery."""
    for item in items:
        if item.get_closest_marker("ros") is not None and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.flaky(reruns=2, reruns_delay=2))


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: end-to-end checks (still run by CI)")
    config.addinivalue_line("markers", "ros: needs rclpy and a DDS middleware")
    config.pluginmanager.register(_RerunCauses(), "direg_rerun_causes")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Any:
    """A failed test that ran node processes carries each node's log tail in its report (and so
    in the rerun causes): the node's side of a timeout is otherwise lost with its tmp folder."""
    outcome = yield
    report = outcome.get_result()
    if report.when != "call" or not report.failed:
        return
    for name, value in getattr(item, "funcargs", {}).items():
        tail = getattr(value, "tail", None)
        if callable(tail) and hasattr(value, "proc"):  # a ros_support.NodeProcess
            try:
                report.sections.append((f"log of node fixture {name!r} (last lines)", tail()))
            except OSError:
                pass


class _RerunCauses:
    """Why each rerun test failed on its try: the rerun plugin reports only that it reran, so a
    flaky test's cause would be lost from the CI log."""

    def __init__(self) -> None:
        self.causes: list[str] = []

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        if report.outcome != "rerun":
            return
        crash = getattr(report.longrepr, "reprcrash", None)
        cause = crash.message if crash is not None else str(report.longrepr).strip()[-500:]
        logs = "".join(
            f"\n  [{title}]\n{text}" for title, text in report.sections if "node" in title
        )
        self.causes.append(f"{report.nodeid}: {cause}"[:2000] + logs[-3000:])

    def pytest_terminal_summary(self, terminalreporter: pytest.TerminalReporter) -> None:
        if self.causes:
            terminalreporter.section("why the rerun tests failed on their earlier tries")
            for line in self.causes:
                terminalreporter.write_line(line)
