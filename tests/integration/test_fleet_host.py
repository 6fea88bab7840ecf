"""Several robots in one `fleet host` process: same keys, same behaviour, fewer processes."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from fleet_harness import launched, processes_mentioning, run_fleet, watching, write_config

from fleet.config import load_config

pytestmark = pytest.mark.integration


def test_launch_with_three_robots_per_process_converges(tmp_path: Path) -> None:
    config_path = write_config(tmp_path, fleet={"robots_per_process": 3})
    labels = load_config(config_path).robot_labels()
    with launched(config_path, "--duration", "30", log_dir=tmp_path / "logs") as launcher:
        with watching(config_path) as watcher:
            watcher.wait_for(lambda: all(watcher.latest(label)[0] for label in labels), 60, "a pose from every robot")
            hosts = [p for p in processes_mentioning(str(config_path)) if " host " in p[1]]
            assert len(hosts) == 3, f"9 robots at 3 per process make 3 hosts: {hosts}"
            time.sleep(22.0)
            errors = {}
            for label in labels:
                pose, reference = watcher.latest(label)
                assert pose is not None and reference is not None
                dt = pose.t - reference.t
                errors[label] = math.hypot(
                    pose.x - reference.x - reference.vx * dt, pose.y - reference.y - reference.vy * dt
                )
            with watcher.lock:
                statuses = {label: watcher.statuses[label][-1] for label in labels if watcher.statuses.get(label)}
        assert launcher.wait(timeout=60) == 0
    assert max(errors.values()) < 0.05, f"formation error after settling: {errors}"
    assert set(statuses) == set(labels), "every hosted robot publishes its own status"


def test_host_names_unknown_robots(tmp_path: Path) -> None:
    config_path = write_config(tmp_path)
    result = run_fleet("host", str(config_path), "--robots", "0/0/0,7/7/7")
    assert result.returncode == 2
    assert "--robots" in result.stderr and "7/7/7" in result.stderr
