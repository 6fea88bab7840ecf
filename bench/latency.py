"""Latency through the hierarchy: from the leader's control step to the command of a robot one,
two and three levels down, in a multi-process fleet (a chain 0 -> 1 -> 2 -> 3, one process each).

Every robot runs as `fleet host --trace` with one robot (its own process and zenoh session,
as `fleet agent`), and publishes a Trace per step: the step's start t (= the `t` of the
Reference it publishes), when its (v, ω) command went to the bridge, the `t` of the reference it
used and when that reference reached its process (a callback subscriber in the same process).
From these, per hop and per chain:
- transport: parent's step start -> the reference is in the child's process (the parent's own
  computation before its put, zenoh client -> router -> client, decode in the callback);
- age at command: parent's step start -> child's step start that used it (adds the wait for
  the child's next tick: up to one period, since the loops are not phase-locked);
- end to end: leader's step start -> the command of the robot k levels down, following the
  chain of references actually used.

The floor beside it, in the same run (bench/floor.py): a bare subscriber's latency, a 190 B
reference put through the router to a callback in another process, one hop. Issue 13's target
for level k is k × (floor hop p99 + 2 ms); each level's transport and end-to-end p99 are
reported with that target and as a ratio to it.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import benchlib
import floor
import zenoh
from fleet_harness import write_config

from fleet.config import load_config
from fleet.contract.wire import Trace, decode
from fleet.runtime.zenoh_session import open_session


def chain_config(directory: Path, rate_hz: float) -> Path:
    data = benchlib.fleet_dict([1, 1, 1], rate_hz=rate_hz)
    for level in data["levels"]:
        level["offsets"] = [[-2.0, 0.0]]
    return write_config(directory, data)


def run(rate_hz: float, duration_s: float, warmup_s: float) -> dict[str, object]:
    with tempfile.TemporaryDirectory(prefix="bench-latency-") as tmp:
        directory = Path(tmp)
        config_path = chain_config(directory, rate_hz)
        config = load_config(config_path)
        labels = config.robot_labels()
        traces: dict[int, dict[float, Trace]] = defaultdict(dict)
        lock = threading.Lock()
        numbers = {str(label): n for n, label in enumerate(labels)}

        def on_trace(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr).split("/trace/", 1)[1]
            trace = decode(Trace, sample.payload.to_bytes())
            with lock:
                traces[numbers[key]][trace.t] = trace

        processes: list[subprocess.Popen[bytes]] = []
        with benchlib.Router(config_path, directory / "router.log"):
            try:
                with open_session(config.zenoh, wait_s=10.0) as session:
                    session.declare_subscriber(f"fleet/{config.fleet.name}/trace/**", on_trace)
                    for label in labels:
                        with (directory / f"{label.key().replace('/', '-')}.log").open("wb") as out:
                            processes.append(
                                subprocess.Popen(
                                    benchlib.fleet_argv(
                                        "host",
                                        str(config_path),
                                        "--robots",
                                        str(label),
                                        "--trace",
                                        "--duration",
                                        str(duration_s + warmup_s + 30.0),
                                    ),
                                    cwd=benchlib.REPO,
                                    stdin=subprocess.DEVNULL,
                                    stdout=out,
                                    stderr=subprocess.STDOUT,
                                )
                            )
                    deadline = time.monotonic() + 60.0
                    while time.monotonic() < deadline:
                        with lock:
                            if all(any(tr.src >= 0 for tr in traces[n].values()) for n in range(1, len(labels))):
                                break
                        time.sleep(0.2)
                    else:
                        raise RuntimeError("the chain never came up")
                    time.sleep(warmup_s)
                    with lock:
                        for n in traces:
                            traces[n].clear()
                    time.sleep(duration_s)
                    with lock:
                        snapshot = {n: dict(ts) for n, ts in traces.items()}
            finally:
                for process in processes:
                    benchlib.stop_process(process)
        benchlib.assert_gone(str(config_path))
    return analyse(snapshot, len(labels), 1.0 / rate_hz)


def analyse(traces: dict[int, dict[float, Trace]], robots: int, period_s: float) -> dict[str, object]:
    transport: dict[int, list[float]] = defaultdict(list)
    age: dict[int, list[float]] = defaultdict(list)
    processing: dict[int, list[float]] = defaultdict(list)
    end_to_end: dict[int, list[float]] = defaultdict(list)
    transport_chain: dict[int, list[float]] = defaultdict(list)
    unmatched = 0
    for level in range(robots):
        for trace in traces.get(level, {}).values():
            processing[level].append(trace.cmd - trace.t)
            if level == 0:
                continue
            age[level].append(trace.t - trace.src_t)
            if trace.src_rx > 0.0:
                transport[level].append(trace.src_rx - trace.src_t)
            # Walk up the references actually used, back to the leader's step.
            hops, node, number, ok = [], trace, level, True
            while number > 0:
                parent = traces.get(node.src, {}).get(node.src_t)
                if parent is None or node.src != number - 1 or node.src_rx <= 0.0:
                    ok = False
                    break
                hops.append(node.src_rx - node.src_t)
                node, number = parent, number - 1
            if not ok:
                unmatched += 1
                continue
            end_to_end[level].append(trace.cmd - node.t)
            transport_chain[level].append(sum(hops))
    ms = 1e3
    return {
        "period_ms": period_s * ms,
        "hop_transport_ms": {str(k): benchlib.percentiles(v, ms) for k, v in sorted(transport.items())},
        "hop_age_at_command_ms": {str(k): benchlib.percentiles(v, ms) for k, v in sorted(age.items())},
        "step_processing_ms": {str(k): benchlib.percentiles(v, ms) for k, v in sorted(processing.items())},
        "chain_transport_ms": {str(k): benchlib.percentiles(v, ms) for k, v in sorted(transport_chain.items())},
        "end_to_end_ms": {str(k): benchlib.percentiles(v, ms) for k, v in sorted(end_to_end.items())},
        "unmatched_chains": unmatched,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rate-hz", type=float, default=50.0)
    parser.add_argument("--duration", type=float, default=30.0, help="seconds measured")
    parser.add_argument("--warmup", type=float, default=3.0)
    parser.add_argument("--floor-s", type=float, default=20.0, help="seconds of the floor's hop latency (0: none)")
    args = parser.parse_args()
    bench = benchlib.Run("latency")
    floor_hop = floor.floor_latency(args.floor_s, args.rate_hz) if args.floor_s > 0 else None
    results = run(args.rate_hz, args.duration, args.warmup)
    results.update(rate_hz=args.rate_hz, duration_s=args.duration)
    chain: dict[str, dict[str, float]] = results["chain_transport_ms"]  # type: ignore[assignment]
    e2e: dict[str, dict[str, float]] = results["end_to_end_ms"]  # type: ignore[assignment]
    if floor_hop is not None:
        results["floor"] = floor_hop
        results["target_margin_ms"] = TARGET_MARGIN_MS
        results["targets"] = against_floor(chain, e2e, floor_hop["hop_ms"].get("p99"))
    targets: dict[str, dict[str, float]] = results.get("targets", {})  # type: ignore[assignment]
    summary = "; ".join(
        f"level {k}: transport p50/p99 {chain[k]['p50']:.2f}/{chain[k]['p99']:.2f} ms, "
        f"end-to-end p50/p99 {e2e[k]['p50']:.1f}/{e2e[k]['p99']:.1f} ms"
        + (f" (target {targets[k]['target_ms']:.1f} ms)" if k in targets else "")
        for k in sorted(chain)
        if chain[k].get("n")
    )
    if floor_hop is not None:
        summary += f"; floor hop p50/p99 {floor_hop['hop_ms']['p50']:.2f}/{floor_hop['hop_ms']['p99']:.2f} ms"
    bench.finish(results, summary)


TARGET_MARGIN_MS = 2.0
"""Issue 13's allowance per level on top of the transport floor: level k within k × (hop + 2 ms)."""


def against_floor(
    chain: dict[str, dict[str, float]], e2e: dict[str, dict[str, float]], floor_hop_p99_ms: float | None
) -> dict[str, dict[str, float]]:
    """Per level k: the target k × (floor hop p99 + 2 ms), and transport and end-to-end p99 over it."""
    if floor_hop_p99_ms is None:
        return {}
    rows = {}
    for level in sorted(chain):
        if not chain[level].get("n") or not e2e.get(level, {}).get("n"):
            continue
        target_ms = int(level) * (floor_hop_p99_ms + TARGET_MARGIN_MS)
        rows[level] = {
            "target_ms": round(target_ms, 3),
            "transport_p99_over_target": round(chain[level]["p99"] / target_ms, 3),
            "end_to_end_p99_over_target": round(e2e[level]["p99"] / target_ms, 3),
            "transport_p99_over_floor_hops": round(chain[level]["p99"] / (int(level) * floor_hop_p99_ms), 3),
        }
    return rows


if __name__ == "__main__":
    main()
