"""The map and the planner's decisions as a person sees them: in the scene (recorded and live) and the plot."""

from __future__ import annotations

from pathlib import Path

from fleet.config import load_config
from fleet.contract.wire import Obstacle, Plan, PlanCommand
from fleet.observe.plot import load_run, plot_run
from fleet.observe.record import Recording
from fleet.observe.scene import SceneState
from fleet.observe.scene_foxglove import scene_update
from fleet.ops.simulate import simulate

REPO = Path(__file__).resolve().parents[2]
CORRIDOR = REPO / "configs" / "corridor.toml"
T = 1_800_000_000.0


def test_the_scene_draws_the_map_the_polygons_heard_and_the_planned_slots() -> None:
    config = load_config(CORRIDOR)
    state = SceneState(config.hierarchy, world=config.world_map)
    square = [[1.0, 1.0], [2.0, 1.0], [2.0, 2.0]]
    assert state.observe(
        f"fleet/{config.fleet.name}/obstacle/tri", Obstacle(t=T, x=1.0, y=1.0, radius_m=0.0, points=square)
    )
    command = PlanCommand(level=1, phi=0.5, alpha=1.0, beta=1.0, gamma=0.0, start=T + 1, duration=4.0)
    plan = Plan(t=T, state="reshaping", commands=[command], slots_ahead=[[5.0, 1.0], [5.0, -1.0]])
    assert state.observe(f"fleet/{config.fleet.name}/plan", plan)
    scene = state.snapshot(T)
    assert len(scene.polygons) == 3  # two walls of the map, the triangle heard
    assert scene.planned == ((5.0, 1.0), (5.0, -1.0))
    encoded = scene_update(scene).encode()  # protobuf: the entities' ids are in it as they are
    assert b"polygons" in encoded and b"planned" in encoded
    state.observe(f"fleet/{config.fleet.name}/plan", Plan(t=T + 2, state="clear"))
    assert state.snapshot(T + 2).planned == ()


def test_a_recorded_plan_and_the_map_reach_the_plot(tmp_path: Path) -> None:
    config = load_config(CORRIDOR)
    recording = Recording(tmp_path / "run.mcap", config=config, config_text=CORRIDOR.read_text())
    try:
        simulate(config, 12.0, T, recording)
    finally:
        recording.close()
    run = load_run(tmp_path / "run.mcap")
    assert len(run.world.polygons) == 2
    assert run.plans and run.plans[0][1] == "reshaping" and "north wall" in run.plans[0][2]
    assert plot_run(run, tmp_path / "run.png").stat().st_size > 10_000
