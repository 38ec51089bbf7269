"""How ``portcas demo`` ends: a scripted simulator that reaches its script's end has finished (not
crashed); a procedure that did not complete fails the demo, naming a busy host when it was one."""

from __future__ import annotations

import logging
import subprocess
import sys
from typing import Any

import pytest

from apps.demo import HostLoad, _outcome, cpu_pressure_some_us
from apps.launch import Pipeline

PSI = "some avg10=12.50 avg60=3.00 avg300=1.00 total=22013737673\nfull avg10=0.00 total=0\n"


def _exited(code: int) -> subprocess.Popen[bytes]:
    p = subprocess.Popen([sys.executable, "-c", f"raise SystemExit({code})"])
    p.wait()
    return p


def test_a_cleanly_ended_simulator_is_finished_and_any_other_exit_is_an_error() -> None:
    pipe = Pipeline("tcp/127.0.0.1:1", 0, [("simulator", _exited(0))])
    assert pipe.check(may_finish=("simulator",)) == ["simulator"]
    with pytest.raises(RuntimeError, match="simulator exited with code 0"):
        pipe.check()  # not expected to end: an error, as before
    crashed = Pipeline("tcp/127.0.0.1:1", 0, [("simulator", _exited(3))])
    with pytest.raises(RuntimeError, match="simulator exited with code 3"):
        crashed.check(may_finish=("simulator",))


def test_cpu_pressure_total_is_read_from_the_some_line() -> None:
    assert cpu_pressure_some_us(PSI) == 22013737673
    assert cpu_pressure_some_us("full avg10=0.00 total=5\n") is None
    assert cpu_pressure_some_us("some avg10=0.00 total=x\n") is None


def _summary(completed: bool, wait_pct: float | None, load: float | None) -> dict[str, Any]:
    return {
        "rates_hz": {"pose": 160.0},
        "sim": {"phase": "clipping", "criteria": {"a": True, "b": False, "c": False}, "score": 10},
        "host": {"cpu_count": 2, "cpu_wait_pct": wait_pct, "load_per_core_mean": load},
        "procedure": {"script": "expert", "completed": completed},
    }


def test_an_incomplete_procedure_fails_the_demo_and_names_a_busy_host(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with caplog.at_level(logging.INFO):
        assert _outcome(_summary(True, 8.0, 0.9), judge_procedure=True) == 0
        assert [r.levelname for r in caplog.records] == ["INFO", "INFO"]  # result and host
        caplog.clear()
        assert _outcome(_summary(True, 85.0, 4.3), judge_procedure=True) == 0
        assert [r.levelname for r in caplog.records] == ["INFO", "INFO"]  # said, not blamed
        assert "host: CPU wait 85.0 %, load 4.3 per core on 2 cores (busy" in caplog.text
        caplog.clear()
        assert _outcome(_summary(False, 8.0, 0.9), judge_procedure=True) == 1
        assert "ended without completing (phase clipping, CVS 1/3, score 10, errors 0)" in (
            caplog.text
        )
        assert "busy" not in caplog.text
        caplog.clear()
        assert _outcome(_summary(False, 85.0, 4.3), judge_procedure=True) == 1
        assert "most likely because the host was busy (CPU wait 85.0 %, load 4.3 per core" in (
            caplog.text
        )
        caplog.clear()
        # A --duration run (or the careless script) is not expected to complete: said, not failed.
        assert _outcome(_summary(False, 8.0, 0.9), judge_procedure=False) == 0
        assert [r.levelname for r in caplog.records] == ["INFO", "INFO"]


def test_busy_means_load_above_the_demos_own() -> None:
    assert not HostLoad.too_busy({"cpu_wait_pct": 20.0, "load_per_core_mean": 1.0})
    # The demo with the machine to itself (its own services queue for a core): not busy.
    assert not HostLoad.too_busy({"cpu_wait_pct": 88.7, "load_per_core_mean": 2.92})
    assert HostLoad.too_busy({"cpu_wait_pct": 91.8, "load_per_core_mean": 4.84})
    assert HostLoad.too_busy({"cpu_wait_pct": None, "load_per_core_mean": 4.0})
    assert not HostLoad.too_busy({"cpu_wait_pct": None, "load_per_core_mean": None})
