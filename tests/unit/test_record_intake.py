"""A live recorder's intake on injected arrivals: what it writes, what it counts, what it leaves out.

No zenoh: payloads are queued as the subscriber's callback queues them, and the file is read back
with the `mcap` library, so the metadata is checked against what the file holds."""

from __future__ import annotations

import json
import math
import random
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from fleet.cli import EXIT_USAGE, main
from fleet.config import load_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Batch, Pose, Reference, Status, decode, encode, encode_batch, encode_fields, read_fields
from fleet.core.hierarchy import Label
from fleet.observe.plot import load_run
from fleet.observe.record import Recording
from fleet.observe.record_intake import Intake
from fleet.observe.record_ledger import METADATA_NAME
from fleet.observe.record_options import (
    OptionError,
    RecordOptions,
    parse_levels,
    parse_rate_hz,
    parse_robots,
)
from fleet.observe.scene import Mark, Scene, safety_summary

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "example1.toml"
T0 = 1.8e9
RATE_HZ = 50.0


def _pose(t: float, k: int) -> bytes:
    return encode_fields(Pose, (t, 0.5 * k, 1.0 + 0.001 * t % 1.0, 0.25, 1.0, -0.125))


def _reference(t: float, k: int) -> bytes:
    return encode_fields(Reference, (t, 0.5 * k, 2.0, 1.0, 0.0, 0.0, 0.0, 0.3, 1.0, 0.0, 0.1, 0.0, 0.0))


def _run(
    tmp_path: Path, options: RecordOptions, seconds: float = 2.0, lost: set[tuple[Label, int]] | None = None
) -> tuple[Intake, Path, list[Label]]:
    """Every robot of Example 1 at 50 Hz for `seconds`: a pose and a reference a period, a status every
    25 periods (after that period's pose, as an agent puts them); the poses in `lost` never arrive."""
    config = load_config(CONFIG)
    keys = Keys(config.fleet.name)
    labels = config.robot_labels()
    path = tmp_path / "run.mcap"
    recording = Recording(path, config=config, config_text=CONFIG.read_text())
    intake = Intake(recording, keys, options)
    for period in range(1, int(seconds * RATE_HZ) + 1):
        t = T0 + period / RATE_HZ
        for k, label in enumerate(labels):
            if not options.admits(label):
                continue  # the subscriptions leave it out: the router never sends it
            if (label, period) not in (lost or set()):
                intake.put(t, keys.pose(label), _pose(t, k))
            intake.put(t, keys.reference(label), _reference(t, k))
            if period % 25 == 0:
                intake.put(t, keys.status(label), encode(Status(t=t, state="running", periods=period)))
        if period % 10 == 0:
            intake.drain()
    intake.drain()
    recording.close(metadata=lambda: intake.ledger.metadata(options.describe(), T0, t))
    return intake, path, labels


def _file(path: Path) -> tuple[Counter[str], dict[str, dict[str, str]], dict[str, list[bytes]]]:
    """Per topic the count in the file's statistics, the metadata, and the messages themselves."""
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = Counter({summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()})
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        messages: dict[str, list[bytes]] = {}
        for _schema, channel, message in reader.iter_messages():
            messages.setdefault(channel.topic, []).append(message.data)
    return counts, metadata, messages


def test_the_metadata_says_what_the_file_holds_and_which_poses_never_came(tmp_path: Path) -> None:
    config = load_config(CONFIG)
    labels = config.robot_labels()
    lost = {(labels[3], period) for period in range(30, 37)} | {(labels[5], 60)}
    intake, path, labels = _run(tmp_path, RecordOptions(), lost=lost)
    counts, metadata, messages = _file(path)
    recorded = metadata[METADATA_NAME]
    channels = json.loads(recorded["channels"])
    for topic, count in counts.items():
        assert channels[topic][1] == count, topic  # written, as the file's statistics count it
    keys = Keys(config.fleet.name)
    for label in labels:
        pose = keys.pose(label)
        assert channels[pose][0] == counts[pose] == 100 - sum(1 for who, _ in lost if who == label)
    totals = json.loads(recorded["totals"])
    # statuses at periods 25, 50, 75, 100: 75 periods between the first and the last
    assert totals["poses_expected"] == 75 * len(labels)
    assert totals["poses_missed"] == len(lost)
    assert totals["written"] == sum(counts.values())
    missing = json.loads(recorded["robots_missing"])
    assert missing == {
        str(labels[3]): {"poses_expected": 75, "poses_missed": 7, "periods_missed": 0},
        str(labels[5]): {"poses_expected": 75, "poses_missed": 1, "periods_missed": 0},
    }
    assert counts["/scene"] >= 15 and json.loads(recorded["families"])["/scene"]["written"] == counts["/scene"]
    # the fast path's JSON is the wire's fields, as the models give them
    first = json.loads(messages[keys.pose(labels[2])][0])
    assert first == decode(Pose, _pose(T0 + 1 / RATE_HZ, 2)).model_dump()
    first = json.loads(messages[keys.reference(labels[2])][0])
    assert first == decode(Reference, _reference(T0 + 1 / RATE_HZ, 2)).model_dump()
    assert "poses 667 of 675 the robots put (98.81 %, 8 missed)" in intake.ledger.summary()
    gaps = load_run(path).gaps()
    assert {label for _, _, label in gaps} == {labels[3]}  # one lost pose is within the usual spacing
    begin, end, _ = gaps[0]
    assert end - begin == pytest.approx(8 / RATE_HZ)


def test_a_rate_limit_writes_the_rate_asked_and_counts_the_rest(tmp_path: Path) -> None:
    options = RecordOptions(rate_hz=parse_rate_hz(["pose=10", "status=1"]))
    intake, path, labels = _run(tmp_path, options)
    counts, metadata, _ = _file(path)
    keys = Keys(load_config(CONFIG).fleet.name)
    for label in labels:
        assert counts[keys.pose(label)] == 20  # 2 s at 10 Hz: on a grid, not every 6th of 50 Hz
        assert counts[keys.reference(label)] == 100
        assert counts[keys.status(label)] == 2
        assert intake.ledger.rate_limited[keys.pose(label)] == 80
    assert json.loads(metadata[METADATA_NAME]["options"])["rate_hz"] == {"pose": 10.0, "status": 1.0}
    assert json.loads(metadata[METADATA_NAME]["totals"])["poses_missed"] == 0  # left out is not missed


def test_robot_and_level_filters_keep_only_their_keys(tmp_path: Path) -> None:
    labels = load_config(CONFIG).robot_labels()
    options = RecordOptions(robots=parse_robots("0/0/0,2/*/1", labels))
    assert options.robots == (Label(0, 0, 0), *(label for label in labels if label.level == 2 and label.j == 1))
    _, path, _ = _run(tmp_path, options)
    counts, metadata, _ = _file(path)
    assert {topic.split("/pose/")[1] for topic in counts if "/pose/" in topic} == {str(r) for r in options.robots}
    assert json.loads(metadata[METADATA_NAME]["options"])["robots"] == [str(label) for label in options.robots]
    keys = Keys("f")
    subscribed = [zenoh.KeyExpr(e) for e in options.key_expressions(keys)]
    assert any(e.intersects(zenoh.KeyExpr(keys.status(Label(0, 0, 0)))) for e in subscribed)
    assert not any(e.intersects(zenoh.KeyExpr(keys.pose(Label(1, 0, 1)))) for e in subscribed)
    assert any(e.intersects(zenoh.KeyExpr(keys.formation(1))) for e in subscribed)
    assert any(e.intersects(zenoh.KeyExpr(keys.mission)) for e in subscribed)
    levels = RecordOptions(levels=parse_levels("1", 2))
    assert levels.admits(Label(1, 0, 2)) and not levels.admits(Label(2, 1, 1))


def test_every_key_but_the_cell_copies_is_subscribed_poses_and_references_in_their_batches() -> None:
    keys = Keys("f")
    subscribed = [zenoh.KeyExpr(e) for e in RecordOptions().key_expressions(keys)]
    robot = Label(2, 1, 3)
    for key in (keys.batch(robot), keys.status(robot), keys.mission, keys.formation(2), keys.obstacle("a")):
        assert any(e.intersects(zenoh.KeyExpr(key)) for e in subscribed), key
    # On their own keys they would make every robot put its reference for the recorder alone.
    for key in (keys.pose(robot), keys.reference(robot), keys.cell(robot, -1, 2)):
        assert not any(e.intersects(zenoh.KeyExpr(key)) for e in subscribed), key


def test_a_filter_subscribes_to_the_batches_of_the_processes_that_run_its_robots() -> None:
    keys = Keys("f")
    groups = [[Label(0, 0, 0), Label(1, 0, 1)], [Label(1, 0, 2), Label(2, 1, 1)], [Label(2, 1, 2)]]
    subscribed = RecordOptions(levels=(2,)).key_expressions(keys, groups)
    assert keys.batch(Label(1, 0, 2)) in subscribed and keys.batch(Label(2, 1, 2)) in subscribed
    assert keys.batch(Label(0, 0, 0)) not in subscribed


def test_a_batch_is_written_as_its_payloads_on_their_own_keys_and_a_stranger_in_it_refused(tmp_path: Path) -> None:
    config = load_config(CONFIG)
    keys = Keys(config.fleet.name)
    labels = config.robot_labels()
    groups = [labels[0:3], labels[3:9]]  # a host of the leader and two others, and one of six
    path = tmp_path / "batches.mcap"
    recording = Recording(path, config=config)
    intake = Intake(recording, keys, RecordOptions(levels=(2,)), groups)
    for period in range(1, 11):
        t = T0 + period / RATE_HZ
        poses = {label.key(): _pose(t, k) for k, label in enumerate(labels[3:9])}
        poses[labels[1].key()] = _pose(t, 99)  # not of this host: refused, however well formed
        references = {label.key(): _reference(t, k) for k, label in enumerate(labels[3:9])}
        intake.put(t, keys.batch(labels[3]), encode_batch(t, poses, references))
    intake.put(t, keys.batch(labels[4]), encode_batch(t, {}, {}))  # no process's key
    intake.put(t, keys.batch(labels[0]), b"\xc1")  # garbage
    intake.drain()
    recording.close(metadata=lambda: intake.ledger.metadata({}, T0, t))
    counts, metadata, messages = _file(path)
    level_two = [label for label in labels[3:9] if label.level == 2]
    assert level_two and {topic for topic in counts if topic.startswith("fleet/")} == {
        key for label in level_two for key in (keys.pose(label), keys.reference(label))
    }  # level 1's robots in the batch are left out by --levels, as on their own keys
    assert all(counts[keys.pose(label)] == 10 for label in level_two)
    assert (
        json.loads(messages[keys.pose(level_two[0])][0])
        == decode(Pose, _pose(T0 + 1 / RATE_HZ, labels[3:9].index(level_two[0]))).model_dump()
    )
    recorded = metadata[METADATA_NAME]
    assert json.loads(recorded["batches"]) == {
        keys.batch(labels[3]): 10,
        keys.batch(labels[4]): 1,
        keys.batch(labels[0]): 1,
    }
    assert intake.ledger.refused == Counter(
        {keys.batch(labels[3]): 10, keys.batch(labels[4]): 1, keys.batch(labels[0]): 1}
    )
    assert json.loads(recorded["channels"])[keys.pose(level_two[0])] == [10, 10]


def test_a_hosts_batches_of_changing_robots_are_each_written_whole(tmp_path: Path) -> None:
    config = load_config(CONFIG)
    keys = Keys(config.fleet.name)
    labels = config.robot_labels()
    recording = Recording(tmp_path / "changing.mcap", config=config)
    intake = Intake(recording, keys, RecordOptions(), [labels])  # one host of every robot
    present = [labels, labels[:4] + labels[5:], labels, labels[2:]]  # a robot missing, back, two gone
    for period, robots in enumerate(present * 3, start=1):
        t = T0 + period / RATE_HZ
        poses = {label.key(): _pose(t, k) for k, label in enumerate(robots)}
        intake.put(t, keys.batch(labels[0]), encode_batch(t, poses, {}))
    intake.drain()
    recording.close(metadata=lambda: intake.ledger.metadata({}, T0, t))
    counts, _, messages = _file(tmp_path / "changing.mcap")
    for label in labels:
        expected = 3 * sum(label in robots for robots in present)
        assert counts[keys.pose(label)] == intake.ledger.received[keys.pose(label)] == expected, label
        assert intake.ledger.robots[label].poses == expected
    assert json.loads(messages[keys.pose(labels[8])][-1])["x"] == 0.5 * 6  # its place in the last batch


def test_a_batch_is_the_bytes_of_its_model() -> None:
    poses, references = {"1/0/1": _pose(T0, 1)}, {"1/0/1": _reference(T0, 1), "2/1/1": _reference(T0, 2)}
    payload = encode_batch(T0 + 0.5, poses, references)
    assert payload == encode(Batch(t=T0 + 0.5, pose=poses, reference=references))
    assert decode(Batch, payload) == Batch(t=T0 + 0.5, pose=poses, reference=references)
    with pytest.raises(ValueError):
        encode_batch(0.0, poses, references)  # a time no clock gives: through the model, refused


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--rate-hz", "pose=0"], "--rate-hz"),
        (["--rate-hz", "poses=10"], "--rate-hz"),
        (["--rate-hz", "pose"], "--rate-hz"),
        (["--rate-hz", "pose=fast"], "--rate-hz"),
        (["--robots", "9/9/9"], "--robots"),
        (["--robots", "1/x/2"], "--robots"),
        (["--levels", "7"], "--levels"),
        (["--levels", ","], "--levels"),
    ],
)
def test_bad_record_options_exit_2_naming_the_option(
    args: list[str], named: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["record", str(CONFIG), "-o", str(tmp_path / "x.mcap"), *args]) == EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0], err
    assert not (tmp_path / "x.mcap").exists()


def test_option_parsers_refuse_what_they_cannot_carry_out() -> None:
    assert parse_rate_hz(["pose=10,reference=5", "scene=2"]) == {"pose": 10.0, "reference": 5.0, "scene": 2.0}
    for bad in ("pose=-1", "pose=inf", "alive=1"):
        with pytest.raises(OptionError, match="--rate-hz"):
            parse_rate_hz([bad])
    assert parse_levels("0,2,2", 2) == (0, 2)


def test_the_closest_pair_is_the_brute_force_one() -> None:
    rng = random.Random(7)
    for n in (2, 3, 40, 300):
        marks = tuple(
            Mark(Label(2, k // 10, k % 10), rng.uniform(-50, 50), rng.uniform(-20, 20), 0.0) for k in range(n)
        )
        best, pair = math.inf, ("", "")
        for k, a in enumerate(marks):
            for b in marks[k + 1 :]:
                gap = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
                if gap < best:
                    best, pair = gap, (str(a.label), str(b.label))
        summary = safety_summary(Scene(T0, marks, (), (), {}))
        assert summary.closest_m == pytest.approx(best, abs=1e-12) and (summary.first, summary.second) == pair


def test_a_long_recording_holds_no_index_that_grows_with_each_flush(tmp_path: Path) -> None:
    """A recorder flushes a chunk a second so that a SIGKILL loses at most that; the MCAP writer keeps every
    chunk's index until the summary at close. With a message index per channel (40 channels here) that
    grew 10 MB an hour; without, what is held for an hour of flushes is about 1.5 MB."""
    import tracemalloc

    recording = Recording(tmp_path / "long.mcap")
    data = json.dumps({"t": T0}).encode()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for second in range(600):  # ten minutes of a 40-channel fleet at a flush a second
            for channel in range(40):
                recording.write_json(f"/fleet/mem/pose/1/0/{channel}", Pose, data, T0 + second)
            recording.flush()
        grown_mb = (tracemalloc.get_traced_memory()[0] - before) / 1e6
    finally:
        tracemalloc.stop()
    recording.close()
    assert grown_mb < 0.5, f"held {grown_mb:.2f} MB after 600 flushes (at most 0.5 MB: 3 MB an hour)"
    with (tmp_path / "long.mcap").open("rb") as stream:
        reader = make_reader(stream)
        assert sum(1 for _ in reader.iter_messages(topics=["/fleet/mem/pose/1/0/7"])) == 600, "still read by topic"


def test_a_live_recorders_scene_takes_at_most_its_share_of_the_time(tmp_path: Path) -> None:
    config = load_config(CONFIG)
    keys = Keys(config.fleet.name)
    counts = []
    for share in (None, 1e-6):  # every 0.1 s of log time; or no sooner than a million times its cost
        recording = Recording(tmp_path / f"scene-{share}.mcap", config=config, scene_share=share)
        for period in range(250):  # 5 s at 50 Hz
            t = T0 + period / RATE_HZ
            labels = config.robot_labels()
            values = np.array([read_fields(Pose, _pose(t, k)) for k in range(len(labels))])
            recording.write_rows(Pose, [keys.pose(label) for label in labels], values, [b"{}"] * len(labels), t)
        recording.close()
        counts.append(recording.written["/scene"])
    assert counts[0] >= 45 and counts[1] == 1 + 1, counts  # the first, and the last one at close
