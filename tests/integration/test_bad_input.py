"""Garbage on every key and query a running fleet listens to: rejected, counted, nothing lost."""

from __future__ import annotations

import json
import random
import time
from pathlib import Path

import msgpack
import pytest
from fleet_harness import launched, processes_mentioning, run_fleet, slot_distance, watching, write_config

from fleet.config import load_config
from fleet.contract.keys import Keys
from fleet.core.hierarchy import Label
from fleet.runtime.zenoh_session import open_session

pytestmark = pytest.mark.integration


def hostile_payloads(rng: random.Random, now: float) -> list[bytes]:
    reference = {
        "t": now,
        "x": 0.0,
        "y": 0.0,
        "vx": 1.0,
        "vy": 0.0,
        "ax": 0.0,
        "ay": 0.0,
        "theta": 0.0,
        "v": 1.0,
        "omega": 0.0,
    }
    return [
        bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64))),
        msgpack.packb([rng.random() for _ in range(6)]),
        msgpack.packb({"t": now}),
        msgpack.packb({**reference, "x": "east"}),
        msgpack.packb({**reference, "x": float("nan")}),
        msgpack.packb({**reference, "vx": float("inf")}),
        msgpack.packb({**reference, "y": 1e300}),
        msgpack.packb({**reference, "t": now + 3600.0}),  # from the future
        msgpack.packb({**reference, "t": now - 3600.0, "x": 500.0}),  # long stale
        msgpack.packb({"phi": 0.0, "alpha": -2.0, "beta": 1.0, "gamma": 0.0, "start": now, "duration": 1.0}),
        msgpack.packb({"phi": 0.0, "alpha": 1.0, "beta": 1.0, "gamma": 9.0, "start": now, "duration": 1.0}),
        msgpack.packb({"t0": "yesterday"}),
    ]


def test_garbage_everywhere_is_rejected_counted_and_changes_nothing(tmp_path: Path) -> None:
    config_path = write_config(tmp_path, sim={"start_error": [0.0, 0.0, 0.0]})
    config = load_config(config_path)
    keys = Keys(config.fleet.name)
    labels = config.robot_labels()
    victim_parent, victims = Label(1, 0, 1), [Label(2, 1, 1), Label(2, 1, 2), Label(2, 1, 3)]
    targets = [
        keys.reference(victim_parent),
        keys.pose(victim_parent),
        keys.reference(Label(0, 0, 0)),
        keys.formation(1),
        keys.formation(2),
        keys.formation(99),
        keys.mission,
    ]
    rng = random.Random(7)
    with launched(config_path, "--duration", "90", log_dir=tmp_path / "logs"):
        with watching(config_path) as w:
            w.wait_for(lambda: all(all(w.latest(label)) for label in labels), 60, "every robot")
            sent = 0
            with open_session(config.zenoh) as attacker:
                deadline = time.monotonic() + 4.0
                while time.monotonic() < deadline:
                    for key in targets:
                        for payload in hostile_payloads(rng, time.time()):
                            attacker.put(key, payload)
                            sent += 1
                    # Queries with garbage in their payload and parameters are answered or ignored, never fatal.
                    list(
                        attacker.get(
                            f"{keys.every_formation}?junk=\x01",
                            payload=bytes(rng.getrandbits(8) for _ in range(32)),
                            timeout=0.5,
                        )
                    )
                    time.sleep(0.05)
            time.sleep(2.0)
            # Every agent is still alive and every robot still on its slot.
            for label in labels:
                assert processes_mentioning(f"{config_path} --robot {label}"), f"agent {label} died"
            for label in labels:
                assert slot_distance(*w.latest(label)) < 0.05, label
            # The rejections are counted where they were heard.
            for label in victims:
                assert w.statuses[label][-1].rejected > 50, (label, w.statuses[label][-1])
            # No invalid formation command was applied anywhere.
            result = run_fleet("formation", "get", str(config_path), "--json")
            assert result.returncode == 0, result.stderr
            assert [level["commands"] for level in json.loads(result.stdout)] == [0, 0]
    assert sent > 500
