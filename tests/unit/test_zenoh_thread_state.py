"""A zenoh callback's thread keeps its Python thread state once `keep_thread_state` has run on it.

Without it the binding makes a thread state for each callback on zenoh's own threads and destroys it
after (strace: a 16 KB mmap and munmap per message), so a thread-local set in one callback is gone
in the next. With it, what a callback leaves in a thread-local is there for every later one on that
thread: one thread state per zenoh thread for the life of the process."""

from __future__ import annotations

import threading
import time

import zenoh
from local_zenoh import local_client, local_router
from loopback_ports import free_tcp_port

from fleet.runtime.zenoh_session import keep_thread_state

MESSAGES = 40


def callbacks_that_find_their_thread_local(keep: bool) -> tuple[int, int]:
    """(callbacks that found what an earlier callback on their thread left, callbacks after a thread's first)."""
    local = threading.local()
    seen_threads: set[int] = set()
    found = later = 0
    lock = threading.Lock()

    def on_sample(_sample: zenoh.Sample) -> None:
        nonlocal found, later
        if keep:
            keep_thread_state()
        native = threading.get_native_id()
        with lock:
            if native in seen_threads:
                later += 1
                found += getattr(local, "mark", False)
            seen_threads.add(native)
        local.mark = True

    port = free_tcp_port()
    with local_router(port) as router:
        with local_client(port) as client:
            # On zenoh's own thread, as the agents' inboxes (a plain callable would get a Python thread).
            subscriber = client.declare_subscriber("t/reference", zenoh.handlers.Callback(on_sample, indirect=False))
            time.sleep(0.3)  # the subscription reaches the router
            for n in range(MESSAGES):
                router.put("t/reference", str(n).encode())
                time.sleep(0.005)
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                with lock:
                    if found if keep else later >= MESSAGES // 2:
                        break
                time.sleep(0.05)
            subscriber.undeclare()
    return found, later


def test_a_zenoh_thread_keeps_its_python_thread_state_once_kept() -> None:
    # First without (zenoh's threads serve every session of the process: once kept, a thread stays kept).
    found_without, later_without = callbacks_that_find_their_thread_local(keep=False)
    print(f"\nmeasured: without keep_thread_state {found_without} of {later_without} callbacks kept their state")
    found, later = callbacks_that_find_their_thread_local(keep=True)
    assert later >= MESSAGES // 2, f"only {later} of {MESSAGES} callbacks came after their thread's first"
    assert found == later, f"{later - found} of {later} callbacks ran on a fresh thread state"
