"""A robot process runs zenoh on the threads `zenoh_session.ROBOT_RUNTIME` gives it; the router on zenoh's own."""

from __future__ import annotations

from pathlib import Path

import pytest
from fleet_harness import launched, processes_mentioning, task_files, watching, write_config

from fleet.config import load_config
from fleet.runtime.zenoh_session import ROBOT_RUNTIME, RUNTIME_ENV, use_robot_runtime

pytestmark = pytest.mark.integration


def thread_names(pid: int) -> list[str]:
    return [comm.strip() for (comm,) in task_files(pid, "comm")]


def zenoh_pools(names: list[str]) -> set[str]:
    """The tokio runtimes with a thread here: 'rx' of 'rx-0', 'tx' of 'tx-0', ..."""
    return {name.split("-", 1)[0] for name in names if name.split("-", 1)[0] in {"app", "acc", "tx", "rx", "net"}}


def test_launched_agents_receive_on_the_app_runtime_and_send_on_their_own(tmp_path: Path) -> None:
    config_path = write_config(tmp_path)
    labels = load_config(config_path).robot_labels()
    with launched(config_path, "--duration", "40", log_dir=tmp_path / "logs"):
        with watching(config_path) as watcher:
            watcher.wait_for(lambda: all(all(watcher.latest(label)) for label in labels), 60, "every robot")
            found = processes_mentioning(str(config_path))
            agents = [pid for pid, cmdline in found if " agent " in f" {cmdline} "]
            routers = [pid for pid, cmdline in found if " router " in f" {cmdline} "]
            names = {pid: thread_names(pid) for pid in agents + routers}
    pools = {pid: zenoh_pools(threads) for pid, threads in names.items()}
    assert len(agents) == len(labels), f"agent processes: {found}"
    assert len(routers) == 1, f"router processes: {found}"
    for pid in agents:
        assert pools[pid] == {"app", "tx"}, f"agent {pid}: threads {sorted(names[pid])}"
    assert {"rx", "tx"} <= pools[routers[0]], f"the router keeps zenoh's pools: {pools[routers[0]]}"


def test_a_runtime_the_user_set_is_kept() -> None:
    environ: dict[str, str] = {}
    assert use_robot_runtime(environ) == ROBOT_RUNTIME and environ == {RUNTIME_ENV: ROBOT_RUNTIME}
    environ = {RUNTIME_ENV: "(rx: (worker_threads: 1))"}
    assert use_robot_runtime(environ) == "(rx: (worker_threads: 1))"
