"""Randomised closed-loop scenarios of the one-process simulator with the safety filter on.

Small fleets (9 to 40 robots) from random start poses, random valid formation commands (many of them
bring slots together: a squeeze of β or α, a shear γ) and random obstacles standing near the leader's
path. Whatever the command, no two robot centres come closer than min_separation_m, and no centre
comes closer than min_separation_m / 2 to an obstacle's edge (the promise itself, docs/safety.md). The
fraction of runs that end in deadlock (the breaker still firing in the last second) is printed, and a
seed reproduces its run.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fleet.config import parse_config
from fleet.ops.simulate import world_of
from sim.world import SimResult, World, run

SEPARATION_M = 0.5
SHAPES = ((2, 3), (3, 3), (2, 2, 2), (3, 4), (4, 3), (2, 3, 2), (3, 3, 3))  # 9, 13, 15, 16, 17, 21, 40 robots
RUNS = 150
DURATION_S = 4.0
RATE_HZ = 25.0


def random_world(seed: int) -> World:
    """A random fleet, formation command, start and obstacles: valid, and often colliding."""
    rng = np.random.default_rng(seed)
    shape = SHAPES[int(rng.integers(len(SHAPES)))]
    levels = []
    for depth, children in enumerate(shape):
        spacing = rng.uniform(1.2, 2.5) / (1 + depth)
        back = rng.uniform(0.8, 2.0) / (1 + depth)
        offsets = ", ".join(f"[{-back:.3f}, {(j - (children - 1) / 2) * spacing:.3f}]" for j in range(children))
        levels.append(f"[[levels]]\nchildren = {children}\noffsets = [{offsets}]\n")
    alpha, beta = rng.uniform(0.3, 1.5, size=2)
    gamma = rng.uniform(-0.9, 0.9) * np.sqrt(alpha * beta)  # α β > γ²: a valid transform
    level = int(rng.integers(1, len(shape) + 1))
    text = f"""
[fleet]
name = "scenario"
rate_hz = {RATE_HZ}
[leader]
path = "line"
speed_mps = {rng.uniform(0.3, 1.0):.3f}
[robot]
max_speed_mps = 2.0
max_omega_radps = 2.0
min_separation_m = {SEPARATION_M}
{"".join(levels)}
[[schedule]]
at_s = {rng.uniform(0.0, 1.5):.3f}
level = {level}
transform = {{ alpha = {alpha:.4f}, beta = {beta:.4f}, gamma = {gamma:.4f}, phi = {rng.uniform(-1, 1):.4f} }}
duration_s = {rng.uniform(0.0, 2.0):.3f}
"""
    config = parse_config(text, f"seed {seed}")
    world = world_of(config)
    assert world.safety is not None
    reach_m = world.safety.robot_distance_m + 2.0 * world.safety.lookahead_m + 0.05  # every barrier starts positive
    starts = np.array(world.start_poses, dtype=np.float64)
    for n in range(len(starts)):  # each robot near its slot, none inside another's barrier
        for _ in range(100):
            candidate = starts[n] + rng.uniform((-0.8, -0.8, -np.pi), (0.8, 0.8, np.pi))
            if n == 0 or np.min(np.hypot(*(starts[:n, :2] - candidate[:2]).T)) > reach_m:
                starts[n] = candidate
                break
        else:
            starts[n, :2] += 10.0 * (n + 1)  # nowhere near: start far off to the side, still valid
    obstacles = []
    for _ in range(int(rng.integers(0, 4))):
        radius_m = rng.uniform(0.2, 0.7)
        centre = np.array([rng.uniform(1.0, 4.0), rng.uniform(-2.0, 2.0)])
        clear = np.min(np.hypot(*(starts[:, :2] - centre).T)) - radius_m - SEPARATION_M / 2 - 0.3
        if clear > 0.0:
            obstacles.append((*centre, radius_m))
    return dataclasses.replace(world, start_poses=starts, obstacles_xyr_m=np.array(obstacles).reshape(-1, 3))


def closest(world: World, result: SimResult) -> tuple[float, float]:
    """The closest pair of centres and the closest centre to an obstacle's edge over the whole run."""
    xy = result.poses[:, :, :2]
    gaps = np.linalg.norm(xy[:, :, None] - xy[:, None], axis=-1)
    n = xy.shape[1]
    gaps[:, np.arange(n), np.arange(n)] = np.inf
    obstacles = world.obstacles_xyr_m
    edge = np.inf
    if len(obstacles):
        edge = float(np.min(np.linalg.norm(xy[:, :, None] - obstacles[None, None, :, :2], axis=-1) - obstacles[:, 2]))
    return float(gaps.min()), edge


def test_random_scenarios_keep_every_separation() -> None:
    deadlocked = conflicting = 0
    worst_pair_m = worst_edge_m = np.inf
    robots = 0
    for seed in range(RUNS):
        world = random_world(seed)
        result = run(world, DURATION_S, 1.7e9)
        pair_m, edge_m = closest(world, result)
        assert pair_m >= SEPARATION_M, f"seed {seed}: two robots {pair_m:.3f} m apart"
        assert edge_m >= SEPARATION_M / 2, f"seed {seed}: a robot {edge_m:.3f} m from an obstacle's edge"
        worst_pair_m, worst_edge_m = min(worst_pair_m, pair_m), min(worst_edge_m, edge_m)
        assert result.deadlocks is not None
        deadlocked += bool(np.any(result.deadlocks[-round(RATE_HZ) :]))
        robots += len(world.start_poses)
        slots = result.slots
        slot_gaps = np.linalg.norm(slots[:, :, None] - slots[:, None], axis=-1) + np.eye(slots.shape[1]) * 1e9
        conflicting += bool(slot_gaps.min() < SEPARATION_M)
    assert conflicting >= RUNS // 10, "the scenarios must include commands that bring slots together"
    print(
        f"\n{RUNS} runs ({robots} robots, {conflicting} with slots closer than the separation): "
        f"closest pair {worst_pair_m:.3f} m, closest to an obstacle's edge "
        f"{worst_edge_m:.3f} m, ending in deadlock {deadlocked / RUNS:.1%}"
    )


@pytest.mark.parametrize("seed", [3, 17])
def test_a_seed_reproduces_its_run(seed: int) -> None:
    first, second = (run(random_world(seed), DURATION_S, 1.7e9) for _ in range(2))
    assert np.array_equal(first.poses, second.poses)
    assert first.closest_m is not None and second.closest_m is not None
    assert np.array_equal(first.closest_m, second.closest_m)
