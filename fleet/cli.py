"""The `fleet` command. Bad configs and arguments end with one line on stderr and exit status 2."""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from fleet.config import ConfigError, FleetConfig, load_config
from fleet.core.hierarchy import Label
from fleet.ops.process import (
    HEAP_TRIM_PERIOD_S,
    LAUNCHER_PID_ENV,
    control_nice,
    limit_malloc_arenas,
    lower_own_session,
    lower_python_threads,
    session_nice,
    setup_logging,
    stop_on_signals,
    supervised,
    trim_heap_every,
)
from fleet.ops.supervision import EXIT_USAGE, restarts_from_env

if TYPE_CHECKING:
    import threading

    import zenoh

    from fleet.config import ZenohTable
    from fleet.observe.record_options import RecordOptions
    from fleet.runtime.fleet_time import FleetTime

REPO_ROOT = Path(__file__).resolve().parents[1]
DEMO_CONFIG = REPO_ROOT / "configs" / "example1.toml"

log = logging.getLogger("fleet.cli")


class UsageError(Exception):
    """A command line that cannot be carried out; one line for the user."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: {message}")


def _config(path: str) -> FleetConfig:
    return load_config(path)


def _label(config: FleetConfig, text: str) -> Label:
    try:
        label = Label.parse(text)
    except ValueError as error:
        raise UsageError(f"--robot: {error}") from None
    labels = config.robot_labels()
    if label not in labels:
        shown = ", ".join(str(lab) for lab in labels[:12]) + (", ..." if len(labels) > 12 else "")
        raise UsageError(f"--robot: no robot {label} in fleet {config.fleet.name} (robots: {shown})")
    return label


def _positive(name: str, value: float | None) -> float | None:
    if value is not None and not value > 0.0:
        raise UsageError(f"{name}: must be > 0 (got {value:g})")
    return value


def _fleet_time(config: FleetConfig) -> FleetTime:
    """`[time]`'s clock for an agent or host, on this host's wall clock."""
    from fleet.runtime.fleet_time import fleet_time_for

    return fleet_time_for(config)


def _priorities(parent: bool = False) -> tuple[int, int]:
    """The nice steps of a robot process's control loop and of its session group (fleet.ops.process);
    a `parent` (a robot that others build on) leaves its group alone."""
    try:
        threads, group = control_nice(), session_nice()
    except ValueError as error:
        raise UsageError(str(error)) from None
    return threads, 0 if parent else group


def _below_zenoh(priorities: tuple[int, int]) -> str:
    """Once the session is open: the process's Python threads below zenoh's own, and its session's
    group below the router's and the launcher's (fleet.ops.process says why); what the start-up
    line says of it."""
    threads, group = priorities
    said = [f"control loop at nice +{threads} below zenoh's threads" if lower_python_threads(threads) else ""]
    said.append(f"process group at nice {group}" if lower_own_session(group) else "")
    return ", ".join(part for part in said if part) or "priorities untouched"


def _session_unless_stopped(table: ZenohTable, stop: threading.Event, identity: str) -> zenoh.Session | None:
    """A robot process's session, waiting up to 30 s for a router; None if SIGTERM or SIGINT came
    meanwhile: a stop on purpose ends with status 0, which no supervisor takes for a failure
    (`fleet launch` and systemd's Restart=on-failure restart a robot that exits with 1)."""
    from fleet.runtime.zenoh_session import RouterUnreachable, open_session

    try:
        return open_session(table, wait_s=30.0, stop=stop, identity=identity)
    except RouterUnreachable:
        if stop.is_set():
            log.info("stopped while waiting for a router")
            return None
        raise


# ----- commands ---------------------------------------------------------------------------------
def cmd_router(args: argparse.Namespace) -> int:
    from fleet.ops.router import run_router

    config = _config(args.config)
    run_router(config, supervised(), site=args.site)
    return 0


def cmd_agent(args: argparse.Namespace) -> int:
    from fleet.runtime.agent import Agent
    from fleet.runtime.bridge_factory import make_bridge
    from fleet.runtime.fleet_time import attach_source
    from fleet.runtime.sd_notify import Notifier
    from fleet.runtime.zenoh_session import robot_identity, use_robot_runtime

    config = _config(args.config)
    label = _label(config, args.robot)
    _positive("--duration", args.duration)
    priorities = _priorities(parent=bool(config.hierarchy.children(config.hierarchy.by_label(label).number)))
    use_robot_runtime()
    stop = supervised()
    fleet_time = _fleet_time(config)
    restarts = restarts_from_env()
    kept = LAUNCHER_PID_ENV in os.environ  # under `fleet launch`: what a restart needs is kept in out/
    bridge = make_bridge(config, label, fleet_time, kept=kept, resume=restarts > 0)
    table = config.zenoh.at_site(args.site)
    session = _session_unless_stopped(table, stop, args.identity or robot_identity(label))
    if session is None:
        return 0
    with session:
        priority = _below_zenoh(priorities)  # before any thread of ours starts, so that they inherit it
        attach_source(fleet_time, config, session)
        bridge.start()
        agent = Agent(
            config,
            label,
            session,
            bridge,
            fleet_time,
            fleet_time=fleet_time,
            trace=args.trace,
            alone=True,
            restarts=restarts,
            kept=kept,
        )
        log.info(
            "robot %s (number %d) up, %s bridge, %.0f Hz, %s",
            label,
            agent.robot.number,
            config.bridge.kind,
            config.fleet.rate_hz,
            priority,
        )
        notifier = Notifier()
        try:
            agent.run(stop, args.duration, notifier.alive if notifier.enabled else None)
        finally:
            notifier.stopping()
            notifier.close()
            fleet_time.close()
        c = agent.counters
        log.info(
            "stopped after %d periods (%d missed, %d stale, %d payloads rejected)",
            c.periods,
            c.missed_periods,
            c.stale_periods,
            c.rejected,
        )
    return 0


def cmd_host(args: argparse.Namespace) -> int:
    from fleet.runtime.bridge_factory import make_bridge
    from fleet.runtime.fleet_time import attach_source
    from fleet.runtime.host import Host, parse_robots
    from fleet.runtime.sd_notify import Notifier
    from fleet.runtime.zenoh_session import identity_for_robots, use_robot_runtime

    config = _config(args.config)
    try:
        labels = parse_robots(config, args.robots)
    except ValueError as error:
        raise UsageError(f"--robots: {error}") from None
    _positive("--duration", args.duration)
    priorities = _priorities()
    use_robot_runtime()
    stop = supervised()
    fleet_time = _fleet_time(config)
    bridges = [make_bridge(config, label, fleet_time) for label in labels]
    table = config.zenoh.at_site(args.site)
    identity = args.identity or identity_for_robots(config, labels)  # a host speaks for its group only
    session = _session_unless_stopped(table, stop, identity)
    if session is None:
        return 0
    with session:
        priority = _below_zenoh(priorities)
        attach_source(fleet_time, config, session)
        for bridge in bridges:
            bridge.start()
        host = Host(
            config,
            labels,
            session,
            bridges,
            clock=fleet_time,
            trace=args.trace,
            fleet_time=fleet_time,
            restarts=restarts_from_env(),
            kept=LAUNCHER_PID_ENV in os.environ,
        )
        log.info(
            "robots %s up in one process, %s bridges, %.0f Hz, %s",
            ", ".join(map(str, labels)),
            config.bridge.kind,
            config.fleet.rate_hz,
            priority,
        )
        notifier = Notifier()
        try:
            host.run(stop, args.duration, notifier.alive if notifier.enabled else None)
        finally:
            notifier.stopping()
            notifier.close()
            fleet_time.close()
        missed = max(agent.counters.missed_periods for agent in host.agents)
        log.info("stopped after %d periods (%d missed)", host.agents[0].counters.periods, missed)
    return 0


def cmd_launch(args: argparse.Namespace) -> int:
    from fleet.ops.launch import launch

    config = _config(args.config)
    _positive("--duration", args.duration)
    stop = stop_on_signals()
    status = launch(config, args.config, stop, args.duration, args.record, Path(args.log_dir) if args.log_dir else None)
    if status == 0 and args.record:
        print(f"recording: {args.record}")
    return status


def cmd_sim(args: argparse.Namespace) -> int:
    from fleet.observe.record import Recording
    from fleet.ops.simulate import simulate

    config = _config(args.config)
    duration = _positive("--duration", args.duration) or 60.0
    recording = (
        Recording(args.record, config=config, config_text=Path(args.config).read_text()) if args.record else None
    )
    bar = _progress_bar(duration)
    _interrupt_on_sigterm()  # so that the recording is finished, as on Ctrl-C
    try:
        t0 = time.time()
        if recording is not None:
            _record_alive(recording, config, t0)
        result = simulate(config, duration, t0, recording, progress=bar)
    finally:
        bar(duration, done=True)
        if recording is not None:
            recording.close()
    error = result.formation_error_m()
    print(
        f"simulated {len(result.t_s)} steps of {len(result.poses[0])} robots; "
        f"final formation error max {error[-1].max():.4f} m, mean {error[-1].mean():.4f} m"
    )
    if args.record:
        print(f"recording: {args.record}")
    return 0


def _interrupt_on_sigterm() -> None:
    import signal

    def interrupt(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)


def cmd_record(args: argparse.Namespace) -> int:
    from fleet.observe.record import record_fleet

    config = _config(args.config)
    options = _record_options(config, args)
    if args.ros2:
        return _record_ros2(config, args.output)
    limit_malloc_arenas(WATCHER_ARENAS)  # before any thread: its memory levels sooner, and lower
    stop = supervised()
    lower_own_session(WATCHER_NICE)  # below every robot: a recorder short of CPU drops messages, not periods
    trim_heap_every(HEAP_TRIM_PERIOD_S, stop)
    ledger = record_fleet(config, args.output, stop, config_text=Path(args.config).read_text(), options=options)
    print(f"recorded {args.output}: {ledger.summary()}")
    return 0


def _record_ros2(config: FleetConfig, output: str) -> int:
    from fleet.ros2.bag import bag_directory, record_ros2

    if Path(output).exists():
        raise UsageError(f"record: {output} exists already (a rosbag2 is never overwritten)")
    if bag_directory(Path(output)).exists():
        raise UsageError(f"record: {bag_directory(Path(output))} exists: a recording that did not finish (remove it)")
    record_ros2(config, output, supervised())
    print(f"rosbag2: {output}")
    return 0


def cmd_ros2(args: argparse.Namespace) -> int:
    from fleet.ros2.gateway import run_gateway
    from fleet.runtime.zenoh_session import GATEWAY

    config = _config(args.config)
    run_gateway(config, supervised(), identity=_identity(args, GATEWAY))
    return 0


WATCHER_NICE = 19
"""The scheduling group's nice of a recorder or viewer `fleet launch` started: below the robots' (15)."""
WATCHER_ARENAS = 2
"""The malloc arenas a recorder or viewer may make (`limit_malloc_arenas`)."""


def _record_options(config: FleetConfig, args: argparse.Namespace) -> RecordOptions:
    """`fleet record`'s --rate-hz, --robots and --levels, checked against the fleet (exit 2 naming the option)."""
    from fleet.observe.record_options import OptionError, RecordOptions, parse_levels, parse_rate_hz, parse_robots

    try:
        return RecordOptions(
            rate_hz=parse_rate_hz(args.rate_hz or []),
            robots=parse_robots(args.robots, config.robot_labels()) if args.robots is not None else None,
            levels=parse_levels(args.levels, len(config.hierarchy.levels)) if args.levels is not None else None,
        )
    except OptionError as error:
        raise UsageError(str(error)) from None


def _record_alive(recording: object, config: FleetConfig, t_s: float) -> None:
    """In a sim every robot is alive from the start: say so as a live recorder would."""
    from fleet.contract.keys import Keys
    from fleet.contract.wire import Liveliness
    from fleet.observe.record import Recording

    assert isinstance(recording, Recording)
    keys = Keys(config.fleet.name)
    for label in config.robot_labels():
        recording.write(keys.alive(label), Liveliness(t=t_s, alive=True), t_s)


def cmd_sitl(args: argparse.Namespace) -> int:
    config = _config(args.config)
    if args.robot is not None:
        from fleet.ops.sitl_fleet import run_rover

        label = _label(config, args.robot)
        run_rover(config, label, supervised())
        return 0
    from fleet.ops.sitl_fleet import run_sitl_fleet

    stop = supervised(exit_after_s=None)
    return run_sitl_fleet(config, args.config, stop, Path(args.log_dir) if args.log_dir else None)


def cmd_plot(args: argparse.Namespace) -> int:
    from fleet.observe.plot import load_run, plot_run

    if not Path(args.recording).is_file():
        raise UsageError(f"{args.recording}: no such recording")
    run = load_run(args.recording)
    print(f"plot: {plot_run(run, args.output, title=Path(args.recording).name)}")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from fleet.observe.view import serve_view

    config = _config(args.config)
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port: must be 0..65535 (got {args.port})")
    limit_malloc_arenas(WATCHER_ARENAS)
    stop = supervised(exit_after_s=None)
    lower_own_session(WATCHER_NICE)
    trim_heap_every(HEAP_TRIM_PERIOD_S, stop)
    serve_view(config, stop, host=args.host, port=args.port)
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    from fleet.ops.status import observe_once, render_plain, render_table, rich_width, to_json, watch

    config = _config(args.config)
    window = _positive("--window", args.window) or 2.0
    stop = stop_on_signals()
    if args.once:
        status = observe_once(config, window, stop)
        if args.json:
            print(to_json(status))
        elif sys.stdout.isatty() and shutil.get_terminal_size().columns >= rich_width(status):
            from rich.console import Console

            Console().print(render_table(status))
        else:  # a pipe, or a terminal too narrow for every cell: plain lines, nothing cut
            print(render_plain(status))
        return 0
    if args.json:
        raise UsageError("--json needs --once")
    watch(config, stop, window)
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from fleet.observe.replay import replay

    config = _config(args.config)
    speed = _positive("--speed", args.speed) or 1.0
    if not Path(args.recording).is_file():
        raise UsageError(f"{args.recording}: no such recording")
    stop = stop_on_signals()
    count = replay(config, args.recording, stop, speed=speed, retime=args.retime)
    print(f"replayed {count} messages from {args.recording}")
    return 0


def cmd_formation(args: argparse.Namespace) -> int:
    import json

    from fleet.contract.keys import Keys
    from fleet.ops.operator import book_from, held_commands, report, set_formation
    from fleet.runtime.commands import CommandRejected
    from fleet.runtime.fleet_time import tool_clock
    from fleet.runtime.zenoh_session import open_session

    config = _config(args.config)
    if args.action == "set":
        changes = {"phi": args.phi, "alpha": args.alpha, "beta": args.beta, "gamma": args.gamma}
        if all(value is None for value in changes.values()):
            raise UsageError("formation set: name at least one of --phi --alpha --beta --gamma")
        for name, value in [("--in", args.in_s), ("--duration", args.duration)]:
            if not (value >= 0.0 and value < 86_400.0):
                raise UsageError(f"{name}: must be between 0 and 86400 s (got {value:g})")
        if not 1 <= args.level <= len(config.levels):
            raise UsageError(f"--level: fleet {config.fleet.name} has levels 1..{len(config.levels)}, got {args.level}")
        with (
            open_session(config.zenoh, wait_s=5.0, identity=_identity(args, "operator")) as session,
            tool_clock(config, session) as clock,
        ):
            try:
                command, previous, holders = set_formation(
                    config, session, args.level, changes, args.in_s, args.duration, now_s=clock(), force=args.force
                )
            except CommandRejected as error:
                raise UsageError(f"formation set: {error}") from None
        t = command.target
        print(
            f"level {args.level}: phi {previous.phi:.4g} -> {t.phi:.4g}, alpha {previous.alpha:.4g} -> {t.alpha:.4g}, "
            f"beta {previous.beta:.4g} -> {t.beta:.4g}, gamma {previous.gamma:.4g} -> {t.gamma:.4g}; "
            f"from {time.strftime('%H:%M:%S', time.localtime(command.start_s))} over {command.duration_s:g} s; "
            f"held by {holders} agents"
        )
        return 0 if holders > 0 else 1
    with open_session(config.zenoh, wait_s=5.0) as session:
        book = book_from(config, held_commands(session, Keys(config.fleet.name)))
    reports = report(book.formation, time.time())
    if args.json:
        print(json.dumps([r.as_dict() for r in reports], indent=2))
        return 0
    for r in reports:
        d = r.as_dict()
        state = "changing" if r.transitioning else "steady"
        print(
            f"level {r.level}: phi={r.value.phi:.4f} alpha={r.value.alpha:.4f} beta={r.value.beta:.4f} "
            f"gamma={r.value.gamma:.4f}  F={d['F']}  ({state}, {r.commands} commands)"
        )
    return 0


def _identity(args: argparse.Namespace, fallback: str) -> str:
    """--identity, else $FLEET_IDENTITY, else the command's own identity (docs/security.md)."""
    import os

    from fleet.runtime.zenoh_session import IDENTITY_ENV

    return str(args.identity or os.environ.get(IDENTITY_ENV) or fallback)


def cmd_keys(args: argparse.Namespace) -> int:
    from fleet.ops.credentials import generate

    config = _config(args.config)
    out = Path(args.out) if args.out else (Path(config.security.dir) if config.security.dir else None)
    if out is None:
        raise UsageError("keys: name --out DIR or set [security] dir in the config")
    try:
        written = generate(config, out, extra_router_names=args.router_name or [])
    except OSError as error:
        raise UsageError(f"keys: cannot write {out}: {error.strerror or error}") from None
    print(
        f"keys: {len(written.files)} files for fleet {config.fleet.name} in {out}: "
        f"a CA, {len(written.identities)} identities, a MAVLink signing key"
    )
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    import json

    from fleet.ops.preflight import CHECK_RATE_HZ, MIN_DURATION_S, check, render

    config = _config(args.config)
    duration = _positive("--duration", args.duration)
    if duration is not None and not duration >= MIN_DURATION_S:
        raise UsageError(
            f"--duration: must be at least {MIN_DURATION_S:g} s, one step of the check at {CHECK_RATE_HZ:g} Hz "
            f"(got {duration:g})"
        )
    report = check(config, duration)
    print(json.dumps(report.as_dict(), indent=2) if args.json else render(report, config))
    return 0 if report.ok else 1


def cmd_plan(args: argparse.Namespace) -> int:
    import json

    from fleet.ops.plan import plan, render, world_of

    config = _config(args.config)
    duration = _positive("--duration", args.duration) or 60.0
    try:
        world = world_of(config, args.map)
        report = plan(config, duration, world)
    except ValueError as error:
        raise UsageError(f"plan: {error}") from None
    print(json.dumps(report.as_dict(), indent=2) if args.json else render(report, config))
    return 0 if not report.conflict else 1


def cmd_drive(args: argparse.Namespace) -> int:
    from fleet.contract.keys import Keys
    from fleet.contract.wire import Teleop, encode
    from fleet.runtime.fleet_time import tool_clock
    from fleet.runtime.zenoh_session import open_session

    config = _config(args.config)
    label = _label(config, args.robot)
    _positive("--duration", args.duration)
    speed = args.v if args.v is not None else config.leader.speed_mps
    omega = args.omega if args.omega is not None else speed / config.leader.radius_m
    for name, value in (("--v", speed), ("--omega", omega)):
        if not abs(value) < 1e3:
            raise UsageError(f"{name}: must be finite and below 1000 (got {value:g})")
    stop = stop_on_signals()
    key = Keys(config.fleet.name).teleop(label)
    started = time.monotonic()
    with (
        open_session(config.zenoh, wait_s=5.0, identity=_identity(args, "operator")) as session,
        tool_clock(config, session) as clock,  # a teleop's `t` is fleet time, as the robot judges it
    ):
        print(f"driving {label} at v = {speed:g} m/s, omega = {omega:g} rad/s (Ctrl-C stops)")
        while not stop.is_set() and (args.duration is None or time.monotonic() - started < args.duration):
            session.put(key, encode(Teleop(t=clock(), v=speed, omega=omega)))
            stop.wait(0.1)
        session.put(key, encode(Teleop(t=clock(), v=0.0, omega=0.0)))
    return 0


def cmd_obstacle(args: argparse.Namespace) -> int:
    from fleet.contract.keys import Keys
    from fleet.contract.wire import Obstacle
    from fleet.ops.obstacle import obstacle_message, polygon_message, publish_obstacle
    from fleet.runtime.fleet_time import tool_clock
    from fleet.runtime.zenoh_session import open_session

    config = _config(args.config)
    _positive("--duration", args.duration)
    keys = Keys(config.fleet.name)

    def message(t_s: float) -> Obstacle:
        if args.points:
            return polygon_message(t_s, args.points)
        if args.x is None or args.y is None or args.radius is None:
            raise ValueError("--x, --y and --radius (a disc), or --points (a polygon)")
        return obstacle_message(t_s, args.x, args.y, args.radius)

    try:  # checked before anything is opened
        keys.obstacle(args.id)
        first = message(time.time())
    except ValueError as error:
        raise UsageError(f"obstacle: {error}") from None
    stop = stop_on_signals()
    with (
        open_session(config.zenoh, wait_s=5.0, identity=_identity(args, "operator")) as session,
        tool_clock(config, session) as clock,
    ):
        until = "Ctrl-C stops" if args.duration is None else f"for {args.duration:g} s"
        shape = (
            f"a polygon of {len(first.points)} corners"
            if first.points
            else f"at ({first.x:g}, {first.y:g}) m, radius {first.radius_m:g} m"
        )
        print(f"obstacle {args.id} {shape}, at 10 Hz ({until})")
        sent = publish_obstacle(session, keys, args.id, message(clock()), stop, clock, args.duration)
    print(f"obstacle {args.id}: published {sent} times; robots forget it 2 s after the last")
    return 0


def cmd_graph(args: argparse.Namespace) -> int:
    from fleet.ops.graph import render_tree

    print(render_tree(_config(args.config)))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from fleet.observe.plot import load_run, plot_run
    from fleet.ops.launch import launch

    if not DEMO_CONFIG.is_file():
        raise UsageError(f"the demo needs {DEMO_CONFIG} (run it from a clone of the repository)")
    config = _config(str(DEMO_CONFIG))
    out = Path(args.out)
    recording = out / "demo.mcap"
    stop = stop_on_signals()
    print(f"Example 1 of the paper: {len(config.robot_labels())} robots, each its own process, for {args.duration:g} s")
    status = launch(config, str(DEMO_CONFIG), stop, args.duration, str(recording), out / "logs")
    if status != 0:
        return status
    picture = plot_run(load_run(recording), out / "demo.png", title="Example 1: F1 = diag(1, 2), F2 = R(pi/6)")
    print(f"recording: {recording}\npicture:   {picture}")
    return 0


def _progress_bar(total_s: float) -> Callable[..., None]:
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    progress = Progress(
        TextColumn("sim"),
        BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f} s"),
        TimeRemainingColumn(),
        transient=True,
    )
    task = progress.add_task("sim", total=total_s)
    progress.start()

    def update(elapsed_s: float, done: bool = False) -> None:
        progress.update(task, completed=elapsed_s)
        if done:
            progress.stop()

    return update


# ----- parser -----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="fleet", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument(
        "--identity",
        help="open zenoh sessions as this identity when [security] is on (router, robot-L-I-J, operator, tools)",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("router", help="run a zenoh router for the fleet")
    p.add_argument("config")
    p.add_argument("--site", help="apply [zenoh.sites.SITE] (one router per host)")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("agent", help="run one robot's agent")
    p.add_argument("config")
    p.add_argument("--robot", required=True, help="LEVEL/I/J, e.g. 0/0/0 for the leader")
    p.add_argument("--duration", type=float, help="stop after S seconds")
    p.add_argument("--site", help="apply [zenoh.sites.SITE]: connect to that host's router")
    p.add_argument("--trace", action="store_true", help="also publish a Trace per step (bench/latency.py)")
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("host", help="run several robots' agents in one process on one zenoh session")
    p.add_argument("config")
    p.add_argument("--robots", required=True, help="LEVEL/I/J,LEVEL/I/J,... stepped in this order")
    p.add_argument("--duration", type=float, help="stop after S seconds")
    p.add_argument("--site", help="apply [zenoh.sites.SITE]: connect to that host's router")
    p.add_argument("--trace", action="store_true", help="also publish a Trace per robot and step (bench/latency.py)")
    p.set_defaults(func=cmd_host)

    p = sub.add_parser("keys", help="a fleet's CA, certificates, passwords and MAVLink signing key")
    p.add_argument("config")
    p.add_argument("--out", metavar="DIR", help="default: [security] dir")
    p.add_argument(
        "--router-name", action="append", metavar="HOST", help="another name or address for the router certificate"
    )
    p.set_defaults(func=cmd_keys)

    p = sub.add_parser("launch", help="run the whole fleet, one process per robot")
    p.add_argument("config")
    p.add_argument("--duration", type=float, help="seconds after the fleet's start")
    p.add_argument("--record", metavar="FILE.mcap")
    p.add_argument("--log-dir", help="where each process's log goes (default out/<fleet>-logs)")
    p.set_defaults(func=cmd_launch)

    p = sub.add_parser("sim", help="the whole fleet in one process, no network: the ideal run")
    p.add_argument("config")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--record", metavar="FILE.mcap")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("record", help="record every key of a running fleet to MCAP")
    p.add_argument("config")
    p.add_argument("-o", "--output", required=True, metavar="FILE.mcap")
    p.add_argument("--ros2", action="store_true", help="a rosbag2 MCAP of the fleet's ROS 2 topics (docs/ros2.md)")
    p.add_argument(
        "--rate-hz",
        action="append",
        metavar="KIND=HZ",
        help="at most HZ messages a second per key of a family (pose, reference, status, teleop, trace, scene); "
        "repeatable, e.g. --rate-hz pose=10",
    )
    p.add_argument("--robots", metavar="L/I/J,...", help="only these robots' keys (* matches any), e.g. 0/0/0,1/*/*")
    p.add_argument("--levels", metavar="K,...", help="only robots of these levels (0: the leader)")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("ros2", help="the ROS 2 gateway: the fleet on rmw_zenoh's wire (docs/ros2.md)")
    p.add_argument("config")
    p.set_defaults(func=cmd_ros2)

    p = sub.add_parser("sitl", help="SITL rovers (MAVLink 2 on TCP base_port + 10 x number), one process each")
    p.add_argument("config")
    p.add_argument("--robot", help="LEVEL/I/J: run only this robot's rover, in the foreground")
    p.add_argument("--log-dir", help="where each rover's log goes (default out/<fleet>-sitl-logs)")
    p.set_defaults(func=cmd_sitl)

    p = sub.add_parser("plot", help="draw a recorded run")
    p.add_argument("recording", metavar="FILE.mcap")
    p.add_argument("-o", "--output", required=True, metavar="FILE.png")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("view", help="serve the live scene on a Foxglove WebSocket")
    p.add_argument("config")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8765)
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("status", help="a live table of the fleet's robots")
    p.add_argument("config")
    p.add_argument("--once", action="store_true", help="observe for --window seconds, print once, exit")
    p.add_argument("--json", action="store_true", help="with --once: one JSON document")
    p.add_argument("--window", type=float, default=2.0, help="observation window / rate window [s]")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("replay", help="publish a recording back onto zenoh")
    p.add_argument("config", help="the config whose [zenoh] to connect with")
    p.add_argument("recording", metavar="FILE.mcap")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--retime", action="store_true", help="rewrite message times to now")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("formation", help="read or change each level's formation on a running fleet")
    fsub = p.add_subparsers(dest="action", required=True, parser_class=_Parser)
    q = fsub.add_parser("set", help="publish a formation command for one level")
    q.add_argument("config")
    q.add_argument("--level", type=int, required=True)
    for name in ("phi", "alpha", "beta", "gamma"):
        q.add_argument(f"--{name}", type=float, help="only the parameters named change")
    q.add_argument("--in", dest="in_s", type=float, default=1.0, metavar="S", help="start in S seconds (default 1)")
    q.add_argument("--duration", type=float, default=3.0, metavar="S", help="min-jerk transition time (default 3)")
    q.add_argument(
        "--force", action="store_true", help="send it even if two slots come closer than [robot] min_separation_m"
    )
    q.set_defaults(func=cmd_formation)
    q = fsub.add_parser("get", help="print every level's current F and parameters")
    q.add_argument("config")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_formation)

    p = sub.add_parser("check", help="preflight: can every robot follow its planned reference?")
    p.add_argument("config")
    p.add_argument("--duration", type=float, help="seconds of the plan to walk (default: schedule + 20 s, at least 60)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("plan", help="the formation commands the leader's planner would publish (docs/planning.md)")
    p.add_argument("config")
    p.add_argument("--map", help="a GeoJSON file of obstacles added to the config's [map]")
    p.add_argument("--duration", type=float, help="seconds of the path to plan (default 60)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("drive", help="drive an external leader on a sim bridge: teleop (v, omega) at 10 Hz")
    p.add_argument("config")
    p.add_argument("--robot", default="0/0/0")
    p.add_argument("--v", type=float, help="m/s (default [leader] speed_mps)")
    p.add_argument("--omega", type=float, help="rad/s (default speed_mps / radius_m)")
    p.add_argument("--duration", type=float)
    p.set_defaults(func=cmd_drive)

    p = sub.add_parser("obstacle", help="publish an obstacle (a disc or a polygon) robots keep clear of, at 10 Hz")
    p.add_argument("config")
    p.add_argument("--id", required=True, help="the obstacle's name: letters, digits, _ and -")
    p.add_argument("--x", type=float, help="a disc's centre, m (world frame ENU)")
    p.add_argument("--y", type=float)
    p.add_argument("--radius", type=float, help="m")
    p.add_argument("--points", nargs="+", metavar="X,Y", help="a polygon's corners in order, m (instead of a disc)")
    p.add_argument("--duration", type=float, help="stop after S seconds (default: until Ctrl-C)")
    p.set_defaults(func=cmd_obstacle)

    p = sub.add_parser("graph", help="print the hierarchy and each robot's keys")
    p.add_argument("config")
    p.set_defaults(func=cmd_graph)

    p = sub.add_parser("demo", help="Example 1 for about a minute, then its picture")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--out", default="out/demo")
    p.set_defaults(func=cmd_demo)
    return parser


def _log_name(args: argparse.Namespace) -> str:
    """How this process signs its log lines: the command, and for a robot's process its robots."""

    def robot(text: str) -> str:
        try:
            return str(Label.parse(text))
        except ValueError:
            return text.strip()

    if args.command == "agent":
        return f"agent {robot(args.robot)}"
    if args.command == "host":
        robots = [robot(part) for part in args.robots.split(",") if part.strip()]
        return f"host {robots[0]}+{len(robots) - 1}" if robots else "host"
    if args.command == "sitl" and args.robot is not None:
        return f"sitl {robot(args.robot)}"
    return str(args.command)


def main(argv: Sequence[str] | None = None) -> int:
    verbose = False
    try:
        args = build_parser().parse_args(argv)
        verbose = bool(args.verbose)
        setup_logging(_log_name(args), verbose)
        if args.identity:
            from fleet.runtime.zenoh_session import use_identity

            use_identity(args.identity)
        return int(args.func(args))
    except (ConfigError, UsageError) as error:
        print(f"fleet: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    except Exception as error:  # the shells report what failed in one line; -v shows the trace
        if verbose:
            raise
        print(f"fleet: {type(error).__name__}: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
