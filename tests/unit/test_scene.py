"""The scene as pure data, its Foxglove encoding, and the recording that carries it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from fleet.config import load_config, parse_config
from fleet.contract.keys import Keys
from fleet.contract.wire import FAST_FIELDS, Liveliness, Pose, Reference
from fleet.core.hierarchy import Label
from fleet.observe.record import CONFIG_METADATA, Recording
from fleet.observe.recording_reader import read_recording
from fleet.observe.scene import SceneState, formation_error, hierarchy_links
from fleet.observe.scene_foxglove import ERROR_TOPIC, SCENE_TOPIC, TF_TOPIC, frame_transforms, scene_update

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "example1.toml"
T0 = 1.8e9


def _pose(t: float, x: float, y: float) -> Pose:
    return Pose(t=t, x=x, y=y, theta=0.0, v=1.0, omega=0.0)


def _reference(t: float, x: float, y: float) -> Reference:
    return Reference(t=t, x=x, y=y, vx=1.0, vy=0.0, ax=0.0, ay=0.0, theta=0.0, v=1.0, omega=0.0)


def test_links_follow_reference_robots() -> None:
    hierarchy = load_config(CONFIG).hierarchy
    links = hierarchy_links(hierarchy)
    assert len(links) == len(hierarchy) - 1  # a tree: every robot but the leader has one parent
    assert (Label(0, 0, 0), Label(1, 0, 1)) in links
    assert (Label(1, 0, 1), Label(2, 1, 3)) in links  # level 2 hangs under robot number 1
    assert (Label(1, 0, 2), Label(2, 2, 1)) in links


def test_snapshot_holds_robots_slots_links_and_errors() -> None:
    config = load_config(CONFIG)
    keys = Keys("example1")
    state = SceneState(config.hierarchy)
    assert state.observe(keys.pose(Label(0, 0, 0)), _pose(T0, 0.0, 0.0))
    assert state.observe(keys.pose(Label(1, 0, 1)), _pose(T0, 0.0, 4.0))
    assert state.observe(keys.reference(Label(1, 0, 1)), _reference(T0, 0.0, 3.0))
    assert state.observe(keys.reference(Label(2, 1, 1)), _reference(T0, -2.0, 4.0))
    assert not state.observe(keys.pose(Label(7, 0, 1)), _pose(T0, 0.0, 0.0))  # no such robot
    assert not state.observe(keys.status(Label(0, 0, 0)), _pose(T0, 0.0, 0.0))
    scene = state.snapshot(T0 + 0.1)
    assert [m.label for m in scene.robots] == [Label(0, 0, 0), Label(1, 0, 1)]
    assert [m.label for m in scene.slots] == [Label(1, 0, 1), Label(2, 1, 1)]
    assert len(scene.links) == 1  # only between robots both heard from
    link = scene.links[0]
    assert (link.parent, link.child, link.start_m, link.end_m) == (
        Label(0, 0, 0),
        Label(1, 0, 1),
        (0.0, 0.0),
        (0.0, 4.0),
    )
    assert math.isclose(scene.error_m[Label(1, 0, 1)], 1.0)
    error = formation_error(scene, levels=2)
    assert error.levels_m == [1.0, 0.0] and error.worst_m == 1.0 and error.t == T0 + 0.1


def test_rows_observed_at_once_make_the_scene_each_observed_alone_makes() -> None:
    config = load_config(CONFIG)
    keys = Keys("example1")
    labels = config.robot_labels()
    alone, rows = SceneState(config.hierarchy), SceneState(config.hierarchy)
    for model, key, make in ((Pose, keys.pose, _pose), (Reference, keys.reference, _reference)):
        messages = [make(T0 + 0.01 * k, 0.5 * k, -1.0 * k) for k in range(len(labels))]
        topics = [key(label) for label in labels] + [key(Label(7, 0, 1))]  # and a robot of no hierarchy
        messages.append(make(T0, 0.0, 0.0))
        for topic, message in zip(topics, messages, strict=True):
            alone.observe(topic, message)
        values = np.array([[getattr(m, name) for name, _ in FAST_FIELDS[model]] for m in messages])
        assert rows.observe_rows(model, topics, values) == len(labels)
    assert alone.snapshot(T0 + 1.0) == rows.snapshot(T0 + 1.0)


def test_foxglove_messages_encode() -> None:
    config = load_config(CONFIG)
    state = SceneState(config.hierarchy)
    keys = Keys("example1")
    for n, label in enumerate(config.robot_labels()):
        state.observe(keys.pose(label), _pose(T0, float(n), 0.0))
        state.observe(keys.reference(label), _reference(T0, float(n), 0.5))
    scene = state.snapshot(T0)
    assert len(scene.links) == 8
    assert len(scene_update(scene).encode()) > 500
    assert len(frame_transforms(scene).encode()) > 100


def test_recording_writes_scene_liveliness_and_config(tmp_path: Path) -> None:
    config = load_config(CONFIG)
    keys = Keys(config.fleet.name)
    path = tmp_path / "r.mcap"
    recording = Recording(path, config=config, config_text=CONFIG.read_text())
    labels = config.robot_labels()
    for label in labels:
        recording.write(keys.alive(label), Liveliness(t=T0, alive=True), T0)
    for k in range(50):  # 1 s at 50 Hz
        t = T0 + 0.02 * k
        for label in labels:
            recording.write(keys.pose(label), _pose(t, t - T0, 0.0), t)
            recording.write(keys.reference(label), _reference(t, t - T0, 0.1), t)
    recording.close()
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert schemas[SCENE_TOPIC] == "foxglove.SceneUpdate"
    assert schemas[TF_TOPIC] == "foxglove.FrameTransforms"
    assert schemas[ERROR_TOPIC] == "FormationError"
    assert schemas[keys.alive(labels[0])] == "Liveliness"
    assert metadata[CONFIG_METADATA]["toml"] == CONFIG.read_text()
    contents = read_recording(path)
    scenes = [m for m in contents.messages if m.topic == SCENE_TOPIC]
    assert 9 <= len(scenes) <= 12  # every 0.1 s of log time, plus one at close
    assert contents.finished


def test_truncated_recording_reads_up_to_its_last_flush(tmp_path: Path) -> None:
    config = load_config(CONFIG)
    keys = Keys(config.fleet.name)
    path = tmp_path / "r.mcap"
    recording = Recording(path, config=config)
    for k in range(100):
        t = T0 + 0.02 * k
        recording.write(keys.pose(Label(0, 0, 0)), _pose(t, 0.0, 0.0), t)
    recording.flush()
    flushed = path.read_bytes()
    for k in range(100, 130):  # written after the flush: maybe lost, never corrupting
        t = T0 + 0.02 * k
        recording.write(keys.pose(Label(0, 0, 0)), _pose(t, 0.0, 0.0), t)
    recording.close()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(flushed + b"\x05\x00garbage")  # as if killed mid-way through the next record
    contents = read_recording(cut)
    assert not contents.finished
    assert sum(1 for m in contents.messages if m.topic == keys.pose(Label(0, 0, 0))) == 100


def test_a_robot_that_went_silent_leaves_the_scene() -> None:
    config = load_config(CONFIG)
    keys = Keys("example1")
    state = SceneState(config.hierarchy)
    state.observe(keys.pose(Label(0, 0, 0)), _pose(T0 + 5.0, 5.0, 0.0))
    state.observe(keys.pose(Label(1, 0, 1)), _pose(T0, 0.0, 4.0))  # five seconds older: gone
    state.observe(keys.reference(Label(1, 0, 1)), _reference(T0, 0.0, 3.0))
    scene = state.snapshot(T0 + 5.0)
    assert [m.label for m in scene.robots] == [Label(0, 0, 0)]
    assert scene.slots == () and scene.links == () and scene.error_m == {}
    assert len(state.snapshot(T0 + 5.0, forget_after_s=None).robots) == 2


def test_a_key_with_no_model_is_recorded_with_a_schema_of_any_json(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    recording = Recording(path)
    recording.write_schemaless("fleet/example1/newthing/0/0/0", {"t": T0, "level": 3}, T0)
    recording.close()
    with path.open("rb") as stream:
        [(schema, channel, message)] = list(make_reader(stream).iter_messages())
    assert schema.encoding == "jsonschema" and schema.data == b"{}" and channel.message_encoding == "json"
    assert channel.topic == "fleet/example1/newthing/0/0/0" and b'"level": 3' in message.data


def test_the_recorded_config_never_holds_the_signing_key(tmp_path: Path) -> None:
    secret = "ab" * 32
    text = CONFIG.read_text().replace('kind = "sim"', f'kind = "sim"\nsigning_key = "{secret}"')
    config = parse_config(text)
    assert config.bridge.signing_key == secret
    path = tmp_path / "r.mcap"
    Recording(path, config=config, config_text=text).close()
    assert secret.encode() not in path.read_bytes()
    metadata = read_recording(path).metadata[CONFIG_METADATA]
    assert metadata["redacted"] == "bridge.signing_key"
    assert parse_config(metadata["toml"]).bridge.signing_key == "0" * 64  # still a valid config
