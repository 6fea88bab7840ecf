"""`fleet plot` draws a recording's obstacles, and the separation discs when the recorded safety layer is on."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from small_fleet import small_fleet_toml

from fleet.config import parse_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Obstacle, Pose, Reference
from fleet.core.hierarchy import LEADER, Label
from fleet.observe.plot import load_run, plot_run
from fleet.observe.record import Recording

MEM = small_fleet_toml(min_separation_m=None, bridge=False)
SAFE = MEM + "min_separation_m = 0.5\n"
T0 = 1.8e9
KEYS = Keys("mem")
ROBOTS = {LEADER: 0.0, Label(1, 0, 1): 0.6, Label(1, 0, 2): -2.0}


def record(path: Path, text: str, obstacle: bool = True) -> Path:
    recording = Recording(path, config=parse_config(text), config_text=text)
    for k in range(60):
        t = T0 + 0.1 * k
        for label, y in ROBOTS.items():
            recording.write(KEYS.pose(label), Pose(t=t, x=0.1 * k, y=y, theta=0.0, v=1.0, omega=0.0), t)
            slot = Reference(t=t, x=0.1 * k, y=y, vx=1.0, vy=0.0, ax=0.0, ay=0.0, theta=0.0, v=1.0, omega=0.0)
            recording.write(KEYS.reference(label), slot, t)
        if obstacle and 10 <= k < 30:
            recording.write(KEYS.obstacle("rock"), Obstacle(t=t, x=3.0, y=-1.0, radius_m=0.4), t)
    recording.close()
    return path


def test_the_run_knows_its_obstacles_separation_and_closest_pair(tmp_path: Path) -> None:
    run = load_run(record(tmp_path / "safe.mcap", SAFE))
    [(where, (first_s, last_s))] = run.obstacles.items()
    assert where == ("rock", 3.0, -1.0, 0.4)
    assert first_s == pytest.approx(T0 + 1.0) and last_s == pytest.approx(T0 + 2.9)
    assert run.separation_m == 0.5
    assert run.closest is not None and run.closest[1] == pytest.approx(0.6)
    assert {run.closest[2], run.closest[3]} == {"0/0/0", "1/0/1"}
    plain = load_run(record(tmp_path / "plain.mcap", MEM))
    assert plain.separation_m == 0.0, "safety off: no discs"


def pixels(path: Path) -> np.ndarray:
    return np.asarray(matplotlib.image.imread(path))


def test_obstacles_and_discs_are_drawn(tmp_path: Path) -> None:
    run = load_run(record(tmp_path / "safe.mcap", SAFE))
    full = pixels(plot_run(run, tmp_path / "full.png"))
    bare = pixels(
        plot_run(dataclasses.replace(run, obstacles={}, separation_m=0.0, closest=None), tmp_path / "bare.png")
    )
    no_discs = pixels(plot_run(dataclasses.replace(run, separation_m=0.0), tmp_path / "no_discs.png"))
    assert full.shape == bare.shape == no_discs.shape
    drawn = np.abs(full - bare).max(axis=-1) > 0.1
    discs = np.abs(full - no_discs).max(axis=-1) > 0.1
    assert drawn.sum() > 500, "the obstacle and the discs change the picture"
    assert 0 < discs.sum() < drawn.sum(), "the discs alone change part of it"
