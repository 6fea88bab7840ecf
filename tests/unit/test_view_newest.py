"""`fleet view` keeps the newest payload of each key (a process's batch, mostly) and decodes it only when a
frame is drawn."""

from __future__ import annotations

from pathlib import Path

from fleet.config import load_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Pose, Reference, encode, encode_batch, encode_fields
from fleet.observe.batches import BatchReader
from fleet.observe.scene import SceneState
from fleet.observe.view import Newest
from fleet.runtime.zenoh_session import host_groups

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "example1.toml"
T0 = 1.8e9


def test_only_the_newest_payload_of_a_key_reaches_the_scene_and_garbage_is_counted() -> None:
    config = load_config(CONFIG)
    keys = Keys(config.fleet.name)
    leader, follower = config.robot_labels()[:2]
    state = SceneState(config.hierarchy)
    newest = Newest(BatchReader(keys, host_groups(config)))
    for k in range(5):  # as the subscriber's callback stores them, 50 Hz
        newest.payloads[keys.pose(leader)] = encode_fields(Pose, (T0 + 0.02 * k, float(k), 0.0, 0.0, 1.0, 0.0))
    newest.payloads[keys.pose(follower)] = encode(Pose(t=T0, x=-1, y=2.0, theta=0.5, v=0.0, omega=0.0))  # an int x
    newest.payloads[keys.reference(follower)] = b"\xc1garbage"
    assert newest.feed(state) == 2
    assert state.poses[leader].x == 4.0 and state.poses[leader].t == T0 + 0.08
    assert state.poses[follower].x == -1.0  # another encoder's layout: through the model
    assert follower not in state.references and newest.refused == 1
    assert newest.feed(state) == 0 and newest.payloads == {}


def test_a_batch_reaches_the_scene_robot_by_robot_and_a_robot_not_of_its_sender_is_refused() -> None:
    config = load_config(CONFIG)  # one robot a process: each process's batch carries its own robot only
    keys = Keys(config.fleet.name)
    leader, follower = config.robot_labels()[:2]
    state = SceneState(config.hierarchy)
    newest = Newest(BatchReader(keys, host_groups(config)))
    pose = encode_fields(Pose, (T0, 3.0, 1.0, 0.0, 1.0, 0.0))
    reference = encode_fields(Reference, (T0, 3.5, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0))
    newest.payloads[keys.batch(follower)] = encode_batch(T0, {follower.key(): pose}, {follower.key(): reference})
    newest.payloads[keys.batch(leader)] = encode_batch(T0, {follower.key(): pose}, {})  # the leader for another
    assert newest.feed(state) == 2
    assert state.poses[follower].x == 3.0 and state.references[follower].x == 3.5
    assert newest.refused == 1 and leader not in state.poses


def test_a_hosts_batch_with_a_payload_laid_out_otherwise_reaches_the_scene_whole() -> None:
    config = load_config(CONFIG)
    keys = Keys(config.fleet.name)
    labels = config.robot_labels()
    state = SceneState(config.hierarchy)
    newest = Newest(BatchReader(keys, [labels]))  # one host of every robot
    poses = {label.key(): encode_fields(Pose, (T0, float(k), 1.0, 0.0, 1.0, 0.0)) for k, label in enumerate(labels)}
    poses[labels[3].key()] = encode(Pose(t=T0, x=-3, y=2.0, theta=0.5, v=0.0, omega=0.0))  # an int x
    poses[labels[4].key()] = b"\xc1garbage"
    newest.payloads[keys.batch(labels[0])] = encode_batch(T0, poses, {})
    assert newest.feed(state) == len(labels) - 1 and newest.refused == 1
    assert [state.poses[label].x for label in labels if label != labels[4]] == [0.0, 1.0, 2.0, -3.0, 5.0, 6.0, 7.0, 8.0]
