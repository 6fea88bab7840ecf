"""What watching costs in-process, where the machine's changing speed matters least: the recorder's CPU
per message and the live view's per frame, for a fleet of `--robots` in hosts of `--per-process`.

No zenoh and no fleet: each process's batches are built as a host puts them (`encode_batch` of its
robots' poses and references) and given to what the subscriber callback would give them to:
- recorder: `Intake.put`, drained every other period into a `Recording` with the fleet's scene
  (`SCENE_SHARE`, as `fleet record`), `--periods` periods at 50 Hz; CPU (process time) per message;
- view: one frame of `fleet view`: the newest batch of each process fed (`Newest.feed`), the scene
  taken (`SceneState.snapshot`), its SceneUpdate and FrameTransforms built and encoded; CPU a frame.
`--python` runs the same measurement with another checkout's interpreter, from that checkout (its
`.venv/bin/python`), for a before/after pair. The live costs (`watch.py`) are higher on a busy
machine: caches shared with the fleet, the subscriber's thread.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import benchlib

CHECKOUT_ENV = "WATCH_COST_CHECKOUT"
"""Set for the child of `--python`: the checkout whose `fleet` it measures, put first on sys.path
(benchlib puts this one there), so the package is imported in `measure`, not above."""
T0 = 1.8e9
RATE_HZ = 50.0


def _batches(keys: Any, groups: list[list[Any]], t: float) -> list[tuple[str, bytes]]:
    """Every process's batch of one period: its robots' poses and references, as hosts put them."""
    from fleet.contract.wire import Pose, Reference, encode_batch, encode_fields

    out = []
    for group in groups:
        poses = {
            label.key(): encode_fields(Pose, (t, 0.5 * k, 1.0, 0.25, 1.0, -0.125)) for k, label in enumerate(group)
        }
        references = {
            label.key(): encode_fields(Reference, (t, 0.5 * k, 2.0, 1.0, 0.0, 0.0, 0.0, 0.3, 1.0, 0.0, 0.1, 0.0, 0.0))
            for k, label in enumerate(group)
        }
        out.append((keys.batch(group[0]), encode_batch(t, poses, references)))
    return out


def measure(robots: int, per_process: int, periods: int, directory: Path) -> dict[str, Any]:
    """The costs of the checkout this process imports `fleet` from."""
    from fleet_harness import write_config

    from fleet.config import load_config
    from fleet.contract.keys import Keys
    from fleet.observe.batches import BatchReader
    from fleet.observe.record import SCENE_SHARE, Recording
    from fleet.observe.record_intake import Intake
    from fleet.observe.record_options import RecordOptions
    from fleet.observe.scene import SceneState
    from fleet.observe.scene_foxglove import frame_transforms, scene_update
    from fleet.observe.view import Newest
    from fleet.runtime.zenoh_session import host_groups

    followers = (robots - 4) // 3
    config = load_config(
        write_config(directory, benchlib.fleet_dict([3, followers], fleet={"robots_per_process": per_process}))
    )
    keys, groups = Keys(config.fleet.name), [list(group) for group in host_groups(config)]
    arrivals = [_batches(keys, groups, T0 + period / RATE_HZ) for period in range(periods)]

    recording = Recording(directory / "cost.mcap", config=config, scene_share=SCENE_SHARE)
    intake = Intake(recording, keys, RecordOptions(), groups)
    started = time.process_time()
    for period, batches in enumerate(arrivals):
        for key, payload in batches:
            intake.put(T0 + period / RATE_HZ, key, payload)
        if period % 2:
            intake.drain()
    intake.drain()
    recorder_s = time.process_time() - started
    recording.close()
    messages = sum(intake.ledger.received.values())

    state = SceneState(config.hierarchy, world=config.world_map)
    newest = Newest(BatchReader(keys, groups))
    frames = arrivals[:: max(1, int(RATE_HZ / 10))]  # a frame every 0.1 s of the fleet's time
    frame_s = []
    for n, batches in enumerate(frames):
        started = time.process_time()
        newest.payloads.update(batches)
        newest.feed(state)
        scene = state.snapshot(T0 + 0.1 * n)
        scene_update(scene).encode()
        frame_transforms(scene).encode()
        frame_s.append(time.process_time() - started)
    return {
        "robots": len(config.robot_labels()),
        "robots_per_process": per_process,
        "messages": messages,
        "recorder_us_per_message": round(1e6 * recorder_s / messages, 2),
        "recorder_scenes": recording.written["/scene"],
        "view_ms_per_frame": round(1e3 * sorted(frame_s[1:])[len(frame_s[1:]) // 2], 1),  # median, the first warms up
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--robots", default="100,508,1000", help="fleet sizes (3 sub-leaders and their followers)")
    parser.add_argument("--per-process", type=int, default=250, help="robots a host (a batch)")
    parser.add_argument("--periods", type=int, default=250)
    parser.add_argument("--python", help="also measure with this interpreter (another checkout's .venv/bin/python)")
    parser.add_argument("--name", default="watch_cost", help="results file bench/results/NAME.json")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    sizes = [int(n) for n in args.robots.split(",")]
    if args.child:  # one checkout's figures, printed for the parent
        if os.environ.get(CHECKOUT_ENV):
            sys.path.insert(0, os.environ[CHECKOUT_ENV])
        with tempfile.TemporaryDirectory(prefix="bench-watch-cost-") as tmp:
            rows = [measure(n, min(args.per_process, n), args.periods, Path(tmp)) for n in sizes]
        print(json.dumps(rows))
        return
    run = benchlib.Run(args.name)
    results: dict[str, Any] = {}
    for python in [sys.executable, *([args.python] if args.python else [])]:
        root = benchlib.REPO if python == sys.executable else Path(python).absolute().parents[2]
        command = [python, __file__, "--child", "--robots", args.robots]
        command += ["--per-process", str(args.per_process), "--periods", str(args.periods)]
        env = dict(os.environ, **{CHECKOUT_ENV: str(root)})
        done = subprocess.run(command, cwd=root, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"{python}: exit {done.returncode}\n{done.stderr[-2000:]}")
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True)
        which = "this" if python == sys.executable else f"{commit.stdout.strip()} ({root})"
        results[which] = json.loads(done.stdout.strip().splitlines()[-1])
    summary = "; ".join(
        f"{which}: "
        + ", ".join(
            f"{r['robots']} robots {r['recorder_us_per_message']} µs a message, {r['view_ms_per_frame']} ms a frame"
            for r in rows
        )
        for which, rows in results.items()
    )
    run.finish(results, summary)


if __name__ == "__main__":
    main()
