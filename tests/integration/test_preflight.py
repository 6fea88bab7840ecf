"""`fleet check` says beforehand whether the robots can do the planned run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fleet_harness import run_fleet, write_config

pytestmark = pytest.mark.integration


def test_example1_passes_preflight(tmp_path: Path) -> None:
    result = run_fleet("check", str(write_config(tmp_path)), "--json")
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(result.stdout)
    assert report["ok"] and len(report["robots"]) == 9
    for robot in report["robots"]:
        assert robot["max_speed_mps"] == pytest.approx(1.0, abs=1e-6)  # F constant: all move as the leader
        assert robot["slowest_eigenvalue"] < 0  # Theorem 2 holds all along the circle
        assert robot["rest_intervals_s"] == []
    assert report["min_separation_m"] == pytest.approx(1.5, abs=1e-6)


def test_a_broken_limit_fails_and_names_the_robot(tmp_path: Path) -> None:
    # Stretching level 1 by 3 in 2 s makes the outer slots sprint sideways.
    schedule = [{"at_s": 5.0, "level": 1, "transform": {"beta": 6.0}, "duration_s": 2.0}]
    config = write_config(tmp_path, schedule=schedule, robot={"max_speed_mps": 2.0})
    result = run_fleet("check", str(config))
    assert result.returncode == 1, result.stdout
    assert "FAIL 2/1/1: reference speed" in result.stdout or "FAIL 1/0/1: reference speed" in result.stdout


def test_a_stopping_reference_is_reported(tmp_path: Path) -> None:
    leader = {"path": "waypoints", "speed_mps": 1.0, "ramp_s": 2.0, "waypoints": [[10.0, 0.0], [15.0, 5.0]]}
    result = run_fleet("check", str(write_config(tmp_path, leader=leader)), "--json", "--duration", "40")
    report = json.loads(result.stdout)
    for robot in report["robots"]:
        [(start, end)] = robot["rest_intervals_s"]
        assert 10.0 < start < 20.0 and end == pytest.approx(40.0)
        assert robot["slowest_eigenvalue"] == pytest.approx(0.0, abs=1e-9)
