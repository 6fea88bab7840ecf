"""`fleet view`: the fleet's scene, live, on a Foxglove WebSocket.

A zenoh subscription on the fleet's batches (each process's poses and references of a period on
one key, `watch_batch.py`) keeps the newest batch of each process (nothing decoded on arrival: at
1000 robots 100 000 poses and references a second come); every `period_s` the batches that came
are opened and decoded into a `SceneState` and the scene is sent on the same topics a recording
holds (`/scene`, `/tf`, `/formation_error`), so `configs/foxglove-layout.json` serves both. Open
Foxglove, connect to `ws://HOST:PORT` (Foxglove WebSocket), and import the layout. A frame that
takes longer than a period delays the next: the view drops frames, the fleet nothing (it
runs below the robots when `fleet launch` started it, and never blocks a publisher).
"""

from __future__ import annotations

import logging
import threading
import time

import foxglove
import zenoh
from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel

from fleet.config import FleetConfig
from fleet.contract.keys import Keys
from fleet.contract.wire import FAST_FIELDS, Message, Obstacle, Plan, Pose, Reference, WireError, decode, read_fields
from fleet.contract.wire_rows import RowDecoder
from fleet.observe.batches import BatchReader
from fleet.observe.scene import SceneState, formation_error
from fleet.observe.scene_foxglove import (
    ERROR_TOPIC,
    SCENE_TOPIC,
    TF_TOPIC,
    error_json_schema,
    frame_transforms,
    scene_update,
)
from fleet.runtime.zenoh_session import host_groups, open_session

log = logging.getLogger("fleet.observe.view")

DEFAULT_PORT = 8765
VIEW_PERIOD_S = 0.1


def serve_view(
    config: FleetConfig,
    stop: threading.Event,
    host: str = "127.0.0.1",
    port: int = DEFAULT_PORT,
    period_s: float = VIEW_PERIOD_S,
) -> int:
    """Serve the live scene until `stop`; returns the number of scenes sent."""
    state = SceneState(config.hierarchy, world=config.world_map)
    keys = Keys(config.fleet.name)
    newest = Newest(BatchReader(keys, host_groups(config)))

    def on_sample(sample: zenoh.Sample) -> None:  # one dict store, atomic under the GIL; copied only if drawn
        newest.payloads[str(sample.key_expr)] = sample.payload

    server = foxglove.start_server(name=f"fleet {config.fleet.name}", host=host, port=port)
    sent = 0
    try:
        scene_channel = SceneUpdateChannel(SCENE_TOPIC)
        tf_channel = FrameTransformsChannel(TF_TOPIC)
        error_channel = foxglove.Channel(ERROR_TOPIC, schema=error_json_schema())
        with open_session(config.zenoh, wait_s=30.0) as session:
            session.declare_subscriber(keys.every_batch, on_sample)
            log.info("serving fleet %s on ws://%s:%d (Foxglove WebSocket)", config.fleet.name, host, server.port)
            while not stop.wait(period_s):
                newest.feed(state)
                if not state.poses:
                    continue
                now = time.time()
                scene = state.snapshot(now)
                log_ns = int(now * 1e9)
                scene_channel.log(scene_update(scene), log_time=log_ns)
                tf_channel.log(frame_transforms(scene), log_time=log_ns)
                error_channel.log(formation_error(scene, state.levels).model_dump(), log_time=log_ns)
                sent += 1
    finally:
        server.stop()
    log.info("view stopped after %d scenes", sent)
    return sent


class Newest:
    """The newest batch of each process (or payload of each key), decoded only when a frame is drawn."""

    def __init__(self, batches: BatchReader) -> None:
        self.payloads: dict[str, bytes | zenoh.ZBytes] = {}
        """Per key its newest payload, as zenoh gave it: most are replaced before a frame is drawn."""
        self.batches = batches
        self.refused = 0
        self._rows = {Pose: RowDecoder(Pose), Reference: RowDecoder(Reference)}

    def feed(self, state: SceneState) -> int:
        """Decode what arrived since the last call into `state`; returns how many keys changed."""
        taken, self.payloads = self.payloads, {}
        items = list(taken.items())  # at once (C, under the GIL): a callback late on the old dict is harmless
        changed = 0
        for key, zbytes in items:
            payload = zbytes if type(zbytes) is bytes else zbytes.to_bytes()  # type: ignore[union-attr]
            if not self.batches.is_batch(key):
                changed += self._observe(state, [(key, payload)])
                continue
            try:
                opened = self.batches.open(key, payload)
            except WireError:
                self.refused += 1
                continue
            self.refused += opened.strangers
            for model, family in ((Pose, opened.poses), (Reference, opened.references)):
                values, good = self._rows[model].read(family.payloads)
                if all(good):
                    changed += state.observe_rows(model, family.topics, values)
                else:  # one laid out otherwise among them: each through `_decoded`
                    changed += self._observe(state, list(zip(family.topics, family.payloads, strict=True)))
        return changed

    def _observe(self, state: SceneState, pairs: list[tuple[str, bytes]]) -> int:
        """Each (key, payload) decoded on its own into `state`; returns how many were taken."""
        taken = 0
        for robot_key, data in pairs:
            message = _decoded(robot_key, data)
            if message is None:
                self.refused += 1
            else:
                state.observe(robot_key, message)
                taken += 1
        return taken


_MODELS: dict[str, type[Message]] = {"pose": Pose, "reference": Reference, "obstacle": Obstacle, "plan": Plan}


def _decoded(key: str, payload: bytes) -> Message | None:
    """A pose or reference payload read from its fixed layout, else (or an obstacle's, a plan's) through its
    model; None for anything else."""
    parts = key.split("/", 3)
    model = _MODELS.get(parts[2]) if len(parts) >= 3 else None
    if model is None:
        return None
    values = read_fields(model, payload)
    if values is not None:
        return model.model_construct(None, **dict(zip((name for name, _ in FAST_FIELDS[model]), values, strict=True)))
    try:
        return decode(model, payload)
    except WireError:
        return None
