"""A watcher to run inside a network namespace: prints what it hears of a fleet as JSON lines.

`python tests/netns_probe.py CONFIG` prints, every 0.2 s, each robot's latest pose, reference
and status as heard from where it runs (its namespace's router), until SIGTERM.
"""

from __future__ import annotations

import json
import sys
import threading
import time

import zenoh

from fleet.config import load_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Pose, Reference, Status, WireError, decode
from fleet.ops.process import stop_on_signals

PERIOD_S = 0.2


def main(config_path: str) -> int:
    config = load_config(config_path)
    keys = Keys(config.fleet.name)
    stop = stop_on_signals()
    lock = threading.Lock()
    latest: dict[str, dict[str, object]] = {}

    def on_sample(sample: zenoh.Sample) -> None:
        key = keys.parse(str(sample.key_expr))
        if key is None or key.label is None:
            return
        try:
            if key.kind == "pose":
                p = decode(Pose, sample.payload.to_bytes())
                entry: object = [p.t, p.x, p.y, p.v]
            elif key.kind == "reference":
                r = decode(Reference, sample.payload.to_bytes())
                entry = [r.t, r.x, r.y, r.vx, r.vy, r.ax, r.ay]
            elif key.kind == "status":
                entry = decode(Status, sample.payload.to_bytes()).state
            else:
                return
        except WireError:
            return
        with lock:
            latest.setdefault(key.label.key(), {})[key.kind] = entry

    from fleet.runtime.zenoh_session import open_session

    with open_session(config.zenoh, wait_s=30.0) as session:
        session.declare_subscriber(keys.everything, on_sample)
        while not stop.is_set():
            with lock:
                line = json.dumps({"t": time.time(), "robots": latest})
            print(line, flush=True)
            stop.wait(PERIOD_S)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
