"""The one place that builds zenoh configuration and opens sessions.

Agents and tools are clients of a router: in zenoh, peers that reach each other only through a
router do not hear each other, clients do (the router routes for them). Multicast scouting is
always off; the link lease is short so that a frozen process or a cut link is noticed within
about a second (measured in docs/faults.md).

With `[security]` on, every process opens its session as one identity (see docs/security.md):
`router`, `robot-L-I-J`, `operator` or `tools`. Its certificate and password come from the
fleet's key directory; the router also gets the access-control rules built here.
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import threading
import time
from collections.abc import MutableMapping
from pathlib import Path
from typing import Any

import zenoh

from fleet.config import ConfigError, FleetConfig, SecurityTable, ZenohTable
from fleet.contract.keys import Keys
from fleet.contract.tcp import accepts
from fleet.core.hierarchy import LEADER, Label

log = logging.getLogger(__name__)


class RouterUnreachable(RuntimeError):
    """No router answered at any of the configured endpoints in time."""


IDENTITY_ENV = "FLEET_IDENTITY"
ROUTER, OPERATOR, TOOLS = "router", "operator", "tools"
GATEWAY, ROS2 = "ros2-gateway", "ros2"
"""The ROS 2 gateway (`fleet ros2`), and a ROS 2 system's own sessions or router (docs/ros2.md)."""
_process_identity: str | None = None


class KeyMaterialError(ConfigError):
    """A key file that `[security]` needs is missing or unreadable; one line for the user."""


def use_identity(identity: str | None) -> None:
    """The identity this process's sessions open as unless told otherwise (set by the CLI)."""
    global _process_identity
    _process_identity = identity


def robot_identity(label: Label) -> str:
    return f"robot-{label.level}-{label.i}-{label.j}"


def identity_robot(identity: str) -> Label:
    """The robot of a `robot-L-I-J` identity (the inverse of `robot_identity`); ValueError otherwise."""
    if not identity.startswith("robot-"):
        raise ValueError(f"not a robot's identity: {identity!r}")
    return Label.parse(identity.removeprefix("robot-").replace("-", "/"))


def host_groups(config: FleetConfig) -> list[list[Label]]:
    """The robots of each `fleet host` process `fleet launch` starts: the config's robots in order,
    `[fleet] robots_per_process` at a time (one group per robot when it is 1)."""
    labels, size = config.robot_labels(), config.fleet.robots_per_process
    return [labels[first : first + size] for first in range(0, len(labels), size)]


def host_identity(group: list[Label]) -> str:
    """The identity of a host process, named for its first robot: `host-L-I-J`."""
    return "host-" + robot_identity(group[0]).removeprefix("robot-")


def hosted_identities(config: FleetConfig) -> dict[str, list[Label]]:
    """Each host identity of the config and the robots it may speak for (none when
    `robots_per_process` is 1: every agent is then its own robot)."""
    if config.fleet.robots_per_process == 1:
        return {}
    return {host_identity(group): group for group in host_groups(config) if len(group) > 1}


def identity_for_robots(config: FleetConfig, labels: list[Label]) -> str:
    """The identity a process running `labels` opens as: its robot's for one robot, its host's
    when `labels` is one of the config's host groups, else its first robot's."""
    if len(labels) > 1:
        for identity, group in hosted_identities(config).items():
            if group == labels:
                return identity
        log.warning("robots %s are not one host group of the config: opening as the first", labels)
    return robot_identity(labels[0])


def fleet_identities(config: FleetConfig) -> list[str]:
    """Every identity of a fleet: its router, operator, tools, one per robot of the config and
    one per host group when `robots_per_process` > 1."""
    robots = [robot_identity(label) for label in config.robot_labels()]
    ros2 = [GATEWAY, ROS2] if config.ros2.enabled else []
    return [ROUTER, OPERATOR, TOOLS, *robots, *hosted_identities(config), *ros2]


def ros2_keys(config: FleetConfig) -> dict[str, list[str]] | None:
    """The key expressions of the fleet's ROS 2 side the router's rules name (None: `[ros2]` off):
    the graph's tokens, every data key of the domain, the two inputs and the gateway's outputs."""
    if not config.ros2.enabled:
        return None
    name = config.fleet.name
    return {
        "graph": config.ros2.graph_keys(),
        "every": config.ros2.every_key(),
        "inputs": config.ros2.input_keys(name),
        "outputs": config.ros2.output_keys(name),
    }


def open_router(config: FleetConfig, site: str | None = None) -> zenoh.Session:
    """The fleet's router session (for `fleet router`), with its access rules when `[security] acl`."""
    table = config.zenoh.at_site(site)
    return open_session(
        table,
        wait_s=0.0,
        mode="router",
        keys=Keys(config.fleet.name),
        acl_identities=fleet_identities(config),
        acl_hosts=hosted_identities(config),
        acl_ros2=ros2_keys(config),
    )


def default_identity(mode: str) -> str:
    """`--identity`/use_identity, else $FLEET_IDENTITY, else router for a router and tools
    (read-only) for anything else."""
    if mode == "router":
        return ROUTER
    return _process_identity or os.environ.get(IDENTITY_ENV) or TOOLS


def _key_file(security: SecurityTable, name: str) -> str:
    path = Path(security.dir or ".") / name
    try:
        with path.open("rb") as f:
            f.read(1)
    except OSError as error:
        reason = "missing" if isinstance(error, FileNotFoundError) else (error.strerror or str(error)).lower()
        raise KeyMaterialError(
            f"[security] {name} in {security.dir}: {reason} (generate the fleet's keys with `fleet keys CONFIG`)"
        ) from None
    return str(path)


def key_file(security: SecurityTable, name: str) -> str:
    """The path of one file of the fleet's key directory; KeyMaterialError (one line) if unreadable."""
    return _key_file(security, name)


def _password(security: SecurityTable, identity: str) -> str:
    return Path(_key_file(security, f"{identity}.password")).read_text().strip()


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    config.insert_json5(key, json.dumps(value))


def access_rules(
    keys: Keys,
    identities: list[str],
    use_tls: bool,
    use_usrpwd: bool,
    hosts: dict[str, list[Label]] | None = None,
    ros2: dict[str, list[str]] | None = None,
) -> dict[str, Any]:
    """The router's access control: deny by default; every identity may read the fleet and
    receive anything under it; each may publish only what it owns (docs/security.md). A host
    identity (`hosts`) owns what each of its robots owns. With `ros2` (`ros2_keys`), the gateway
    may also speak ROS 2 on its outputs and drive the fleet as an operator does, and a ROS 2 system
    may see the domain and put only on the two inputs (docs/ros2.md)."""
    read = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
    everything = [*read, "put", "delete", "declare_queryable", "reply", "liveliness_token"]
    rules: list[dict[str, Any]] = [
        {
            "id": "deliver",
            "messages": everything,
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [keys.everything],
        },
        {"id": "read", "messages": read, "flows": ["ingress"], "permission": "allow", "key_exprs": [keys.everything]},
        {
            "id": "relay",
            "messages": everything,
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [keys.everything],
        },
        {
            "id": "command",
            "messages": ["put"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [keys.every_formation],
        },
        {
            "id": "answer",
            "messages": ["declare_queryable", "reply"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [keys.every_formation],
        },
        {
            "id": "mission",
            "messages": ["put", "declare_queryable", "reply"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [keys.mission],
        },
        {
            "id": "obstacle",
            "messages": ["put"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [keys.every_obstacle],
        },
        {
            "id": "teleop",
            "messages": ["put"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [keys.every("teleop")],
        },
        {
            "id": "tools",
            "messages": ["liveliness_token"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [keys.every_tool],
        },
    ]
    rules += _ros2_rules(ros2, read, everything) if ros2 is not None else []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for identity in identities:
        subject: dict[str, Any] = {"id": identity}
        if use_tls:
            subject["cert_common_names"] = [identity]
        if use_usrpwd:
            subject["usernames"] = [identity]
        subjects.append(subject)
        granted = ["deliver", "read"]
        if identity == ROUTER:
            granted = ["deliver", "relay"]  # another router enforces its own clients' rules
            granted += ["ros2-deliver", "ros2-relay"] if ros2 is not None else []
        elif identity == GATEWAY:
            granted += ["ros2-deliver", "ros2-read", "ros2-graph", "ros2-out", "obstacle", "teleop"]
        elif identity == ROS2:
            granted = ["ros2-deliver", "ros2-read", "ros2-graph", "ros2-in"]
        elif identity == OPERATOR:
            granted += ["command", "obstacle", "teleop", "tools"]  # `fleet obstacle` and `fleet drive` too
        elif identity == TOOLS:
            granted += ["tools"]
        else:
            owned = (hosts or {}).get(identity) or [identity_robot(identity)]
            rule = f"own-{identity}"
            rules.append(
                {
                    "id": rule,
                    "messages": ["put"],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": [
                        *(
                            k
                            for own in owned
                            for k in (keys.pose(own), keys.cells_of(own), keys.reference(own), keys.status(own))
                        ),
                        keys.batch(owned[0]),  # its watchers' batch, named for its first robot
                    ],
                }
            )
            rules.append(
                {
                    "id": f"alive-{identity}",
                    "messages": ["liveliness_token"],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": [keys.alive(own) for own in owned],
                }
            )
            granted += [rule, f"alive-{identity}", "answer"]
            if LEADER in owned:  # the leader starts the mission and publishes the config's schedule
                granted += ["mission", "command"]
        policies.append({"id": f"policy-{identity}", "rules": granted, "subjects": [identity]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _ros2_rules(ros2: dict[str, list[str]], read: list[str], everything: list[str]) -> list[dict[str, Any]]:
    """The ROS 2 rules: see the domain and its graph, announce oneself in it, put outputs or inputs."""
    seen = [*ros2["every"], *ros2["graph"]]

    def rule(rule_id: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict[str, Any]:
        return {"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": key_exprs}

    return [
        rule("ros2-deliver", everything, "egress", seen),
        rule("ros2-read", read, "ingress", seen),
        rule("ros2-relay", everything, "ingress", seen),
        rule("ros2-graph", ["liveliness_token"], "ingress", ros2["graph"]),
        rule("ros2-out", ["put"], "ingress", ros2["outputs"]),
        rule("ros2-in", ["put"], "ingress", ros2["inputs"]),
    ]


def _secure(
    config: zenoh.Config, security: SecurityTable, mode: str, identity: str, acl: dict[str, Any] | None
) -> None:
    if security.tls:
        _insert(config, "transport/link/tls/root_ca_certificate", _key_file(security, "ca.pem"))
        _insert(config, "transport/link/tls/enable_mtls", True)
        _insert(config, "transport/link/tls/verify_name_on_connect", True)
        cert, key = _key_file(security, f"{identity}.pem"), _key_file(security, f"{identity}.key")
        _insert(config, "transport/link/tls/connect_certificate", cert)
        _insert(config, "transport/link/tls/connect_private_key", key)
        if mode == "router":
            _insert(config, "transport/link/tls/listen_certificate", cert)
            _insert(config, "transport/link/tls/listen_private_key", key)
    if security.usrpwd:
        _insert(config, "transport/auth/usrpwd/user", identity)
        _insert(config, "transport/auth/usrpwd/password", _password(security, identity))
        if mode == "router":
            _insert(config, "transport/auth/usrpwd/dictionary_file", _key_file(security, "users.txt"))
    if security.acl and mode == "router" and acl is not None:
        _insert(config, "access_control", acl)


def build_config(
    table: ZenohTable,
    mode: str = "client",
    identity: str | None = None,
    acl_identities: list[str] | None = None,
    keys: Keys | None = None,
    acl_hosts: dict[str, list[Label]] | None = None,
    acl_ros2: dict[str, list[str]] | None = None,
) -> zenoh.Config:
    """The zenoh configuration of one process. `identity` picks its certificate and password when
    `[security]` is on (default: see `default_identity`); a router also gets the access rules for
    the fleet of `keys` and `acl_identities`."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("transport/link/tx/lease", str(table.lease_ms))
    if mode == "router":
        listen = table.listen_endpoints()
        config.insert_json5("listen/endpoints", json.dumps(listen))
        config.insert_json5(
            "connect/endpoints", json.dumps([e for e in [*table.routers, *table.endpoints()] if e not in listen])
        )
    else:
        config.insert_json5("connect/endpoints", json.dumps(table.endpoints()))
        config.insert_json5("listen/endpoints", "[]")
    security = table.security
    if security is not None:
        who = identity or default_identity(mode)
        acl = None
        if security.acl and mode == "router":
            if keys is None or acl_identities is None:
                raise ValueError("a secured router needs the fleet's keys and identities for its access rules")
            acl = access_rules(keys, acl_identities, security.tls, security.usrpwd, acl_hosts, acl_ros2)
        _secure(config, security, mode, who, acl)
    return config


RUNTIME_ENV = "ZENOH_RUNTIME"
ROBOT_RUNTIME = "(rx: (handover: app), acc: (handover: app), net: (handover: app))"
"""zenoh's thread pools in a robot process (zenoh reads $ZENOH_RUNTIME, in RON, once: when the
process first needs them, at its first session). By default a session runs five tokio runtimes
with six worker threads (app, acc, tx, net, two rx), each parking and waking on its own timers and
I/O. A robot's client session has one link and a few hundred small messages a second: here
receiving (and the callbacks it runs), accepting and network tasks share the app runtime's one
worker, and sending keeps its own, whose task also sends the keep-alives, so that they go out even
while a callback waits for the interpreter lock. Side by side it takes 10-13 % off an agent's CPU
and 16 % off a floor process (docs/benchmarks.md, what we tried)."""


def use_robot_runtime(environ: MutableMapping[str, str] = os.environ) -> str:
    """Give this process zenoh's `ROBOT_RUNTIME` unless $ZENOH_RUNTIME already says what it wants;
    call it before the process's first session (later, zenoh has read it). Returns the one in effect."""
    return environ.setdefault(RUNTIME_ENV, ROBOT_RUNTIME)


def open_session(
    table: ZenohTable,
    wait_s: float = 10.0,
    mode: str = "client",
    identity: str | None = None,
    stop: threading.Event | None = None,
    **acl: Any,
) -> zenoh.Session:
    """Open a session, retrying while no router answers, for at most `wait_s` seconds (or until
    `stop` is set, which raises RouterUnreachable at once)."""
    deadline = time.monotonic() + wait_s
    build_config(table, mode, identity, **acl)  # a missing key file is a usage error, not a retry
    while True:
        try:
            return zenoh.open(build_config(table, mode, identity, **acl))
        except zenoh.ZError as error:
            if time.monotonic() >= deadline or (stop is not None and stop.is_set()):
                raise RouterUnreachable(
                    f"no zenoh router at {', '.join(table.endpoints())} after {wait_s:g} s "
                    f"(start one with `fleet router CONFIG`): {str(error).split(' at ')[0]}"
                ) from None
            time.sleep(0.2)


def answering(table: ZenohTable, timeout_s: float = 0.5) -> str | None:
    """The first endpoint agents connect to (`connect`, else `router`) at which something accepts
    a TCP connection (a plain connect, no session), or None."""
    for endpoint in table.endpoints():
        _, _, address = endpoint.partition("/")
        host, _, port = address.split("#")[0].rpartition(":")
        try:
            if accepts((host.strip("[]"), int(port)), timeout_s):
                return endpoint
        except ValueError:
            continue
    return None


def not_a_router(table: ZenohTable, timeout_s: float = 2.0) -> str | None:
    """Why what answers at `table`'s endpoints is not this fleet's zenoh router, or None when a
    session opens (as this process's identity, so with `[security]` the router proved it holds a
    certificate of the fleet's CA) and names a router it is connected to."""
    config = build_config(table)
    config.insert_json5("transport/unicast/open_timeout", str(int(timeout_s * 1000)))
    try:
        session = zenoh.open(config)
    except zenoh.ZError as error:
        return f"no zenoh session opened within {timeout_s:g} s ({str(error).split(' at ')[0]})"
    try:
        if not list(session.info.routers_zid()):
            return "a zenoh session opened, but no router is on the other side"
    finally:
        session.close()
    return None


def reachable(table: ZenohTable, timeout_s: float = 0.5) -> bool:
    """Whether a router answers where agents will connect: at one of `table.endpoints()`."""
    return answering(table, timeout_s) is not None


MAX_REPLIES = 2048
"""Replies one query keeps at most (every robot answers with up to HISTORY_PER_LEVEL per level)."""


class Replies:
    """Every reply to one query, gathered into a list as zenoh delivers them.

    Not a channel: a bounded FifoChannel blocks whoever delivers into it when full, and the
    one delivering can be this very process's loop, answering the query of another robot it
    hosts from the same session; it would wait for itself, forever (seen with 100 robots in
    hosts of 10, where 100 agents each answer with their commands). The callback only appends,
    on zenoh's thread or the answerer's (`indirect=False`: no thread per query).
    """

    def __init__(self, limit: int = MAX_REPLIES) -> None:
        self._lock = threading.Lock()
        self._replies: list[zenoh.Reply] = []
        self._done = threading.Event()
        self.limit = limit
        self.dropped = 0
        """Replies beyond `limit` waiting: a flood is cut here, not in the asker's loop."""

    def _add(self, reply: zenoh.Reply) -> None:
        with self._lock:
            if len(self._replies) >= self.limit:
                self.dropped += 1
            else:
                self._replies.append(reply)

    def handler(self) -> zenoh.handlers.Callback[zenoh.Reply]:
        return zenoh.handlers.Callback(self._add, self._done.set, indirect=False)

    @property
    def complete(self) -> bool:
        """Whether every reply is in (all answered, or the query timed out)."""
        return self._done.is_set()

    @property
    def waiting(self) -> int:
        """Replies arrived and not yet taken."""
        with self._lock:
            return len(self._replies)

    def take(self, limit: int | None = None) -> list[zenoh.Reply]:
        """The replies that arrived since the last call, the oldest `limit` of them if given."""
        with self._lock:
            if limit is None or limit >= len(self._replies):
                replies, self._replies = self._replies, []
            else:
                replies, self._replies = self._replies[:limit], self._replies[limit:]
        return replies

    def wait(self, timeout_s: float) -> list[zenoh.Reply]:
        """Block until the query is complete (at most `timeout_s`); the replies not yet taken."""
        self._done.wait(timeout_s)
        return self.take()


def get_all(session: zenoh.Session, selector: str, timeout_s: float) -> Replies:
    """A query that keeps every reply. zenoh's default consolidation keeps one reply per key,
    which would drop all but one of the commands that agents hold for the same level."""
    replies = Replies()
    session.get(selector, replies.handler(), consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s)
    return replies


_kept = threading.local()


def keep_thread_state() -> None:
    """Keep the calling thread's Python thread state for the life of the process; call it from a zenoh
    callback that comes every period (an agent's parent's reference).

    A callback runs on one of zenoh's own threads, which Python does not know: for each call the binding
    creates a Python thread state and destroys it after (PyGILState_Ensure and Release). One more Ensure,
    never released, keeps the state, and every later callback on that thread, of any subscriber, reuses
    it (what it saves: docs/benchmarks.md). Once per thread (a thread-local lives in the thread state); a
    no-op where the C API is not at hand."""
    if getattr(_kept, "state", False):
        return
    _kept.state = True
    try:
        ctypes.pythonapi.PyGILState_Ensure()
    except AttributeError:  # not CPython
        pass
