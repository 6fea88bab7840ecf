"""The current results of docs/benchmarks.md from bench/results/*.json.

The headline table (machine, versions, commit, date; what a user sizes a fleet by) is written into
docs/benchmarks.md between its two `make bench` markers, and printed; every figure, row by row, goes
to bench/results/summary.md. `make bench` runs it last; alone it rewrites both from the results there.
"""

from __future__ import annotations

import json
from typing import Any

import benchlib

DOC = benchlib.REPO / "docs" / "benchmarks.md"
BEGIN = "<!-- make bench: the table below is bench/report.py's; edit that, not this -->"
END = "<!-- make bench: end of the table -->"
PENDING = {"planner": "formation planner (issue 25)", "ros2_gateway": "ROS 2 gateway (issue 26)"}
"""Rows the table keeps for benchmarks to come: each fills its row with its own summary line once it writes
bench/results/<name>.json."""


def load(name: str) -> dict[str, Any] | None:
    path = benchlib.RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def load_note(doc: dict[str, Any]) -> str:
    load = doc["load"]
    text = f"{load['start'][0]:.2f} -> {load['end'][0]:.2f}"
    if doc.get("steal_percent"):  # the hypervisor's share of this machine's CPU during the run
        text += f", steal {doc['steal_percent']:g} %"
    return text + (" (disturbed)" if load["disturbed"] else "")


def main() -> None:
    lines = [
        "| benchmark | figure | value | load 1-min (start -> end), CPU stolen by the hypervisor |",
        "|---|---|---|---|",
    ]
    machine = None
    if doc := load("latency"):
        machine = doc["machine"]
        r = doc["results"]
        for level in ("1", "2", "3"):
            c, e, a = (
                r["chain_transport_ms"].get(level, {}),
                r["end_to_end_ms"].get(level, {}),
                r["hop_age_at_command_ms"].get(level, {}),
            )
            if c.get("n"):
                target = r.get("targets", {}).get(level)
                against = (
                    f"; target {target['target_ms']:.1f} ms: p99 {target['transport_p99_over_target']:.2f}x"
                    if target
                    else ""
                )
                lines.append(
                    f"| latency | level {level}: transport leader -> level {level} p50 / p99 / max | "
                    f"{c['p50']:.2f} / {c['p99']:.2f} / {c['max']:.2f} ms{against} | "
                    f"{load_note(doc)} |"
                )
                against = (
                    f"; target {target['target_ms']:.1f} ms: p99 {target['end_to_end_p99_over_target']:.2f}x"
                    if target
                    else ""
                )
                lines.append(
                    f"| latency | level {level}: end to end (incl. tick waits) p50 / p99 / max | "
                    f"{e['p50']:.1f} / {e['p99']:.1f} / {e['max']:.1f} ms{against} | "
                    f"{load_note(doc)} |"
                )
                lines.append(
                    f"| latency | level {level}: age of the parent reference at command p50 / p99 | "
                    f"{a['p50']:.1f} / {a['p99']:.1f} ms | {load_note(doc)} |"
                )
        if hop := r.get("floor"):
            h = hop["hop_ms"]
            lines.append(
                f"| latency | floor: bare put -> callback through the router, one hop, p50 / p99 / max "
                f"(target per level = p99 + {r.get('target_margin_ms', 2.0):g} ms) | "
                f"{h['p50']:.2f} / {h['p99']:.2f} / {h['max']:.2f} ms ({hop['lost']} of {hop['sent']} lost) | "
                f"{load_note(doc)} |"
            )
    if doc := load("accuracy"):
        machine = machine or doc["machine"]
        for r in doc["results"]["rates"]:
            lines.append(
                f"| accuracy | {r['rate_hz']:g} Hz: live / ideal mean error, convergence; transition; steady excess | "
                f"{r['convergence']['ratio_mean']:.2f}x; {r['transition']['ratio_mean']:.2f}x; "
                f"+{r['steady']['excess_mean_mm']:.1f} mm (ideal {1e3 * r['steady']['ideal']['mean_m']:.1f} mm) | "
                f"{load_note(doc)} |"
            )
    for doc in filter(None, (load("scale"), load("scale-shapes"))):
        machine = machine or doc["machine"]
        for r in doc["results"]["cases"]:
            if "error" in r:
                lines.append(
                    f"| scale | {r['robots']} robots, {r['robots_per_process']}/process | "
                    f"{r['error']} | {load_note(doc)} |"
                )
                continue
            lines.append(
                f"| scale | {r['robots']} robots, {r['robots_per_process']}/process: "
                "missed periods mean / worst; slowest robot's step rate; CPU; Pss/robot; start-up; "
                "largest tracking error | "
                f"{100 * r['missed_fraction_mean']:.2f} % / {100 * r['missed_fraction_worst']:.2f} %; "
                + (f"{r['rate_hz_slowest']:.2f} Hz; " if r.get("rate_hz_slowest") is not None else "not measured; ")
                + f"{r['cpu_cores']:.2f} cores ({r['cpu_percent_of_core_per_robot']:.1f} %/robot); "
                f"{r['pss_mb_per_robot']:.1f} MB; {r['startup_s']:.1f} s; "
                + (
                    f"{1e3 * r['tracking_error_worst_m']:.1f} mm ({r['tracking_error_robots']} robots running)"
                    if "tracking_error_worst_m" in r
                    else "not measured"
                )
                + f" | {load_note(doc)} |"
            )
            if "cpu_per_robot_over_floor" in r:
                f = r["floor"]
                lines.append(
                    f"| scale | {r['robots']} robots, {r['robots_per_process']}/process: CPU per robot / floor CPU "
                    f"per process ({f['processes']} bare processes beside it) | "
                    f"{r['cpu_per_robot_over_floor']:.2f}x ({r['cpu_percent_of_core_per_robot']:.2f} % / "
                    f"{f['cpu_percent_of_core_per_process']:.2f} %) | {load_note(doc)} |"
                )
    for name, watched in (("agent_cost", ""), ("agent_cost_watched", ", every reference watched by a viewer")):
        doc = load(name)
        if not doc:
            continue
        machine = machine or doc["machine"]
        r = doc["results"]
        if "error" in r:
            what = f"agents beside floor processes in one fleet{watched}"
            lines.append(f"| agent cost | {what} | {r['error']} | {load_note(doc)} |")
        else:
            ratio, bare, threads = r["agent_over_floor"], r["agent_over_bare_floor"], r["percent_of_core_by_thread"]
            names = ("python", "zenoh rx", "zenoh tx", "other")
            split = "; ".join(
                f"{kind}: " + " / ".join(f"{threads[kind][name]:.2f}" for name in names) for kind in threads
            )
            switches = r.get("context_switches_per_period")  # since 21 Dec
            woken = (
                "; context switches a period " + ", ".join(f"{k} {v:.1f}" for k, v in switches.items())
                if switches
                else ""
            )
            lines.append(
                f"| agent cost | {r['agents_compared']} followers as agents beside {r['floors_compared']} floor "
                f"and {r['bare_floors_compared']} bare-floor processes (zenoh's default threads), one fleet{watched}: "
                f"agent / floor CPU, mean (windows min-max), agent / bare floor; % of a core by thread "
                f"(Python loop / zenoh rx / zenoh tx / other) | {ratio['mean']:.2f}x "
                f"({ratio['min']:.2f}-{ratio['max']:.2f}x), {bare['mean']:.2f}x; {split}{woken} | {load_note(doc)} |"
            )
    if doc := load("sim_throughput"):
        machine = machine or doc["machine"]
        for r in doc["results"]["sizes"]:
            lines.append(
                f"| sim throughput | {r['robots']} robots at {r['rate_hz']:g} Hz | "
                f"{r['robot_steps_per_s'] / 1e6:.3f} M robot-steps/s, "
                f"{r['real_time_factor']:g}x real time (set-up {r['setup_s']:.2f} s) | {load_note(doc)} |"
            )
    if doc := load("wire_cost"):
        machine = machine or doc["machine"]
        r = doc["results"]
        for name, c in r["codec"].items():
            lines.append(
                f"| wire | {name}: bytes; encode; decode | "
                f"{c['bytes']} B; {c['encode_us']:.1f} us; {c['decode_us']:.1f} us | {load_note(doc)} |"
            )
        z, t = r["zenoh_via_router_us"], r["raw_tcp_us"]
        lines.append(
            "| wire | pose publish -> deliver, zenoh via router, p50 / p99 / max | "
            f"{z['p50']:.0f} / {z['p99']:.0f} / {z['max']:.0f} us | "
            f"{load_note(doc)} |"
        )
        lines.append(
            "| wire | same payload over raw TCP loopback, p50 / p99 / max | "
            f"{t['p50']:.0f} / {t['p99']:.0f} / {t['max']:.0f} us | "
            f"{load_note(doc)} |"
        )
    if doc := load("fleet_time"):
        machine = machine or doc["machine"]
        for name, r in doc["results"].get("links", {}).items():
            e, u = r["error_us"], r["uncertainty_us"]
            lines.append(
                f"| fleet time | {name}: error p50 / max; stated bound p50; readings outside it | "
                f"{e['p50'] / 1e3:.2f} / {e['max'] / 1e3:.2f} ms; {u['p50'] / 1e3:.2f} ms; "
                f"{r['outside_uncertainty']} | {load_note(doc)} |"
            )
    if doc := load("links"):
        machine = machine or doc["machine"]
        for name, r in doc["results"]["profiles"].items():
            stated = r.get("clock_uncertainty_ms", {})
            bound = {k: f"{stated[k]:.1f}" for k in ("p50", "max") if k in stated}
            lines.append(
                f"| links | {name}: error RMS / worst; stale; without fleet time (its bound p50 / max); "
                f"periods without a reference | "
                f"{r['robot']['rms_mm']:.2f} / {r['robot']['worst_mm']:.2f} mm; "
                f"{100 * r['stale_fraction']:.1f} %; {100 * r.get('no_time_fraction', 0.0):.1f} % "
                f"({bound.get('p50', '-')} / {bound.get('max', '-')} ms); "
                f"{100 * r['missing_fraction']:.1f} % | {load_note(doc)} |"
            )
    if doc := load("safety"):
        machine = machine or doc["machine"]
        r = doc["results"]
        for count, c in r["filter_per_robot_step"].items():
            binding = f"; {c['binding_us']:.0f} us binding" if "binding_us" in c else ""
            lines.append(
                f"| safety | filter per robot-step, {count} neighbours | "
                f"{c['pass_through_us']:.0f} us passing through{binding} | {load_note(doc)} |"
            )
        for n in r["neighbourhood"]:
            lines.append(
                f"| safety | neighbours from the wire, {n['robots']} robots: one robot's bookkeeping per period | "
                f"{n['per_period_us'] / 1e3:.1f} ms ({n['validated_per_period']} poses validated) | {load_note(doc)} |"
            )
        sim = r["sim_1000"]
        lines.append(
            f"| safety | sim, {sim['robots']} robots: real-time factor safety on / off | "
            f"{sim['safety_on_real_time_factor']:g}x / {sim['safety_off_real_time_factor']:g}x | {load_note(doc)} |"
        )
    if machine:
        lines.append("")
        lines.append(
            f"Machine: {machine['nproc']} CPUs, {machine['cpu_model']}, Python {machine['python']}, "
            f"eclipse-zenoh {machine['zenoh']}, numpy {machine['numpy']}, Linux {machine['kernel']}."
        )
    text = "\n".join(lines) + "\n"
    (benchlib.RESULTS / "summary.md").write_text(text)
    table = "\n".join(headline()) + "\n"
    into_doc(table)
    print(table, end="")


def _when(doc: dict[str, Any]) -> str:
    return f"{doc['when'][:16].replace('T', ' ')}, load {load_note(doc)}"


def headline() -> list[str]:
    """One row per thing a user sizes a fleet by, from the newest results of each benchmark."""
    rows: list[tuple[str, str, dict[str, Any]]] = []
    if (doc := load("agent_cost")) and "error" not in doc["results"]:
        r = doc["results"]
        watched = load("agent_cost_watched")
        also = ""
        if watched and "error" not in watched["results"]:
            also = f"; {watched['results']['agent_over_bare_floor']['mean']:.2f}x with a viewer on every reference"
        rows.append(
            (
                "an agent process against bare zenoh (CPU, side by side)",
                f"{r['agent_over_bare_floor']['mean']:.2f}x a bare zenoh-python process{also}; "
                f"{r['agent_over_floor']['mean']:.2f}x one on the agents' zenoh threads",
                doc,
            )
        )
    for name in ("scale", "scale-shapes"):  # the second: trees of agent processes by shape (docs: sizing)
        doc = load(name)
        for r in doc["results"]["cases"] if doc else []:
            if "error" in r or not r.get("cpu_cores") or (name != "scale" and r["robots_per_process"] != 1):
                continue
            per_core = r["robots"] / r["cpu_cores"]
            shape = (
                "agent processes" if r["robots_per_process"] == 1 else f"robots in hosts of {r['robots_per_process']}"
            )
            if "shape" in r:  # the robots of each level
                shape += f", tree {r['shape']}"
            slowest = f", slowest robot {r['rate_hz_slowest']:.2f} Hz" if r.get("rate_hz_slowest") else ""
            rows.append(
                (
                    f"{r['robots']} {shape} at 50 Hz",
                    f"{r['cpu_cores']:.2f} cores (about {per_core:.0f} a core), worst robot "
                    f"{100 * r['missed_fraction_worst']:.2f} % missed{slowest}; {r['pss_mb_per_robot']:.0f} MB/robot"
                    + (f"; {r['cpu_per_robot_over_floor']:.2f}x the floor" if "cpu_per_robot_over_floor" in r else ""),
                    doc,
                )
            )
    if doc := load("latency"):
        r = doc["results"]
        for level in ("1", "2", "3"):
            e, target = r["end_to_end_ms"].get(level, {}), r.get("targets", {}).get(level)
            if e.get("n"):
                against = f" (target {target['target_ms']:.1f} ms)" if target else ""
                rows.append(
                    (
                        f"leader → level {level} command, end to end",
                        f"p50 {e['p50']:.1f} / p99 {e['p99']:.1f} ms{against}",
                        doc,
                    )
                )
    if doc := load("accuracy"):
        for r in doc["results"]["rates"]:
            rows.append(
                (
                    f"formation error against the ideal run, {r['rate_hz']:g} Hz",
                    f"{r['convergence']['ratio_mean']:.2f}x over the convergence, "
                    f"{r['transition']['ratio_mean']:.2f}x over a transition",
                    doc,
                )
            )
    if doc := load("sim_throughput"):
        for r in doc["results"]["sizes"]:
            if r["robots"] >= 1000:
                rows.append(
                    (
                        f"`fleet sim`, {r['robots']} robots at {r['rate_hz']:g} Hz",
                        f"{r['real_time_factor']:g}x real time",
                        doc,
                    )
                )
    if doc := load("safety"):
        sim = doc["results"]["sim_1000"]
        rows.append(
            (
                f"`fleet sim`, {sim['robots']} robots, safety on / off",
                f"{sim['safety_on_real_time_factor']:g}x / {sim['safety_off_real_time_factor']:g}x real time",
                doc,
            )
        )
    lines = [BEGIN, ""]
    newest = max((d for _, _, d in rows), key=lambda d: d["when"], default=None)
    if newest is not None:
        m = newest["machine"]
        commits = sorted({d.get("commit") or "not recorded (git log bench/results)" for _, _, d in rows})
        lines.append(
            f"Machine: {m['nproc']} CPUs ({m['cpu_model']}), Linux {m['kernel']}, Python {m['python']}, "
            f"eclipse-zenoh {m['zenoh']}, numpy {m['numpy']}; commit {', '.join(commits)}; "
            f"newest run {newest['when'][:10]}."
        )
        lines.append("")
    lines += ["| what | measured | when, 1-min load (start -> end) |", "|---|---|---|"]
    lines += [f"| {what} | {value} | {_when(doc)} |" for what, value, doc in rows]
    for name, what in PENDING.items():
        doc = load(name)
        value = "not measured yet" if doc is None else _pending_value(name, doc)
        lines.append(f"| {what} | {value} | {_when(doc) if doc else '-'} |")
    lines += [
        "",
        "Every figure: bench/results/summary.md. Reproduce: `make bench` (about 25 minutes on two cores).",
        "",
        END,
    ]
    return lines


def _pending_value(name: str, doc: dict[str, Any]) -> str:
    """The row of a benchmark another part added: its own figures where this report knows them, else its
    summary line."""
    r = doc["results"]
    if name == "ros2_gateway" and r.get("cases"):
        c = max(r["cases"], key=lambda c: (c["robots"], c["rate_hz"]))
        return (
            f"{c['robots']} robots at {c['rate_hz']:g} Hz: {c['gateway_cpu_percent']:.1f} % of a core "
            f"({c['cpu_percent_per_robot']:.2f} % a robot), {c['messages_per_s']:.0f} messages/s"
        )
    if name == "planner" and "steps" in r:
        big = r["steps"][max(r["steps"], key=int)]
        routine_ms, search_s = big["routine"]["ms"], big["search"]["ms"] / 1e3
        text = f"{big['robots']} robots: a routine step {routine_ms:.1f} ms, a search {search_s:.1f} s"
        if sweep := r.get("sweep"):
            p, f = sweep["outcomes"]["planner"], sweep["outcomes"]["filter"]
            text += (
                f"; of {sweep['runs']} random worlds {p['through']} got through with it, {f['through']} with the "
                f"safety filter alone ({p['collided']} and {f['collided']} collided)"
            )
        return text
    return str(doc.get("summary", "-"))


def into_doc(table: str) -> None:
    """Replace what lies between the markers of docs/benchmarks.md (both included) with `table`."""
    text = DOC.read_text()
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        raise SystemExit(f"{DOC}: the markers of the results table are missing")
    DOC.write_text(text[:start] + table.rstrip("\n") + text[end + len(END) :])


if __name__ == "__main__":
    main()
