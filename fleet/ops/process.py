"""Process hygiene shared by every long-running command: signals, parent death, logging."""

from __future__ import annotations

import ctypes
import errno
import faulthandler
import logging
import math
import os
import random
import signal
import sys
import threading
import time

# Set by `fleet launch` in the environment of every process it starts.
LAUNCHER_PID_ENV = "FLEET_LAUNCHER_PID"
_PR_SET_PDEATHSIG = 1

CONTROL_NICE = 10
"""How much lower than zenoh's own threads a robot process runs its Python threads (its control
loop): on a machine asked for more than it has, the loop misses periods first while the session's
keep-alives still go out and come in, so that the robot stays on the fleet instead of its lease
expiring. $FLEET_CONTROL_NICE overrides it (0: off)."""
CONTROL_NICE_ENV = "FLEET_CONTROL_NICE"
SESSION_NICE = 15
"""How much lower a robot process that leads its own session (as `fleet launch` starts them) puts
that session's scheduling group once its zenoh session is open. Linux shares the CPU between
sessions' groups first (autogroup) and by nice only within one, so a thread's nice alone does not
rank one process against another: the router, the launcher and the agents still importing (each
its own session, at 0) come before the running agents, which share what is left evenly. Why 15:
a group's weight is 1024 at nice 0, 110 at 10, 36 at 15, 15 at 19; with 100 agents runnable the
router (about 0.3 of a core for 100 agents), beside the launcher's group, gets 1024 / (2 × 1024 +
100 × w) of two cores: 0.16 of a core at 10, too little (all 100 tokens went at once in one of two
runs), 0.36 at 15; at 19 the four agents importing leave the running ones too little for their
own keep-alives (33 drops while starting, against 1 at 15). Only a process `fleet launch` started
(many robots on one machine) does it: a robot's agent started by systemd on its own computer leads
its session too, and there the control loop must not yield to the robot's other software; a process
started from a shell shares that shell's group and leaves it alone. Nor does a robot that others
build on (the leader, a sub-leader: `fleet agent` for a robot with children): every robot below it
waits for its reference, so each period's cascade starts with it, and it uses little CPU. With the
leader's group lowered as well, 103 agents on 2 cores ran the leader at 44-49 Hz in 4 runs of 11 (it
woke 20 ms late and more while the followers' steps of the period before still ran) and the
formation's error grew to 0.16 m; with the four parents' groups at 0, in none of 9
(docs/benchmarks.md). $FLEET_SESSION_NICE overrides it for the others (0: off)."""
SESSION_NICE_ENV = "FLEET_SESSION_NICE"
_AUTOGROUP = "/proc/self/autogroup"


def stop_on_signals(exit_after_s: float | None = None) -> threading.Event:
    """An event set by SIGTERM or SIGINT, so the main loop can reach its `finally` and close.

    With `exit_after_s`, a process whose orderly shutdown hangs (a zenoh close that never
    returns, a vehicle that never answers) ends itself that long after the signal, so that
    nothing outlives the command that started it.
    """
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        if exit_after_s is not None and not stop.is_set():
            watchdog = threading.Timer(exit_after_s, _exit_now, args=(exit_after_s,))
            watchdog.daemon = True
            watchdog.start()
            # Should a native call hold the interpreter so that not even the timer runs, the
            # kernel ends the process a second later (SIGALRM's default action).
            signal.signal(signal.SIGALRM, signal.SIG_DFL)
            signal.alarm(math.ceil(exit_after_s) + 1)
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def _exit_now(after_s: float) -> None:
    sys.stderr.write(f"shutdown did not finish within {after_s:g} s of the signal; exiting now\n")
    # Where each thread stood, so that the log says what hung.
    faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    sys.stderr.flush()
    os._exit(1)


# What a supervised child allows itself between SIGTERM and its forced exit; the launcher
# waits a little longer before it resorts to SIGKILL.
CHILD_SHUTDOWN_S = 4.0


def die_with_launcher() -> None:
    """If started by `fleet launch`, receive SIGTERM when the launcher dies, even by SIGKILL.

    The kernel's parent-death signal does it at once; a watcher thread that sees this process
    re-parented does it within half a second, should the kernel's signal ever be missed (it was,
    rarely, under heavy load, for a child that had lived for seconds).
    """
    launcher = os.environ.get(LAUNCHER_PID_ENV)
    if not launcher or not sys.platform.startswith("linux"):
        return
    launcher_pid = int(launcher)
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)

    def watch() -> None:
        while os.getppid() == launcher_pid:
            time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="launcher watch", daemon=True).start()


def supervised(exit_after_s: float | None = CHILD_SHUTDOWN_S) -> threading.Event:
    """What a process that `fleet launch` may start does first: stop on SIGTERM or SIGINT (and,
    with `exit_after_s`, end itself that long after should its shutdown hang), then follow the
    launcher, so that nothing outlives it. Returns the stop event."""
    stop = stop_on_signals(exit_after_s=exit_after_s)
    die_with_launcher()
    return stop


def _nice_from_env(name: str, default: int) -> int:
    text = os.environ.get(name, "").strip()
    if not text:
        return default
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"${name}: not an integer: {text!r}") from None
    if not 0 <= value <= 19:
        raise ValueError(f"${name}: must be 0 to 19 (got {value})")
    return value


def control_nice() -> int:
    """The nice increment of a robot process's Python threads: $FLEET_CONTROL_NICE, else CONTROL_NICE."""
    return _nice_from_env(CONTROL_NICE_ENV, CONTROL_NICE)


def session_nice() -> int:
    """The nice of a session-leading robot process's group: $FLEET_SESSION_NICE, else SESSION_NICE."""
    return _nice_from_env(SESSION_NICE_ENV, SESSION_NICE)


def lower_own_session(nice: int) -> bool:
    """Put this process's session group (Linux autogroup) at `nice` if `fleet launch` started this
    process, it leads the session and the group is not lower already; whether it did. The kernel lets anyone lower their
    own group but takes one change a tenth of a second machine-wide without privilege: a hundred
    agents coming up at once retry."""
    launched = LAUNCHER_PID_ENV in os.environ
    if nice <= 0 or not launched or not os.path.exists(_AUTOGROUP) or os.getsid(0) != os.getpid():
        return False
    deadline = time.monotonic() + 2.0
    while True:
        try:
            with open(_AUTOGROUP) as f:  # "/autogroup-123 nice 0"
                if int(f.read().split()[-1]) >= nice:
                    return False
            with open(_AUTOGROUP, "w") as f:
                f.write(str(nice))
            return True
        except OSError as error:
            if error.errno != errno.EAGAIN or time.monotonic() > deadline:
                return False
        except (ValueError, IndexError):  # a kernel that says something else there
            return False
        time.sleep(0.02 + 0.1 * random.random())


M_ARENA_MAX = -8
"""glibc's mallopt parameter for the most malloc arenas a process makes (one a thread by default, up to
eight a core)."""


def limit_malloc_arenas(arenas: int) -> bool:
    """Let glibc's malloc make at most `arenas` arenas from now on (threads started later share them);
    whether it took (False off glibc). A recorder's memory rose 17 MB over its first 17 minutes before
    it levelled, and 5.5 MB with two arenas (`MALLOC_ARENA_MAX=2`; under chaos 7.0 against 5.6 MB:
    docs/faults.md)."""
    try:
        libc = ctypes.CDLL(None)
        return bool(libc.mallopt(M_ARENA_MAX, arenas))
    except (OSError, AttributeError):
        return False


HEAP_TRIM_PERIOD_S = 60.0
"""How often a recorder or viewer gives its malloc heap's free pages back (`trim_heap_every`)."""


def release_free_heap() -> bool:
    """Give the pages glibc's malloc holds free, in every arena, back to the system (`malloc_trim(0)`);
    whether any were (False off glibc). A long-lived process that frees as much as it allocates,
    message by message on several threads, otherwise keeps the high-water mark of each arena."""
    try:
        return bool(ctypes.CDLL(None).malloc_trim(0))
    except (OSError, AttributeError):
        return False


def trim_heap_every(period_s: float, stop: threading.Event) -> threading.Thread:
    """A daemon thread that calls `release_free_heap` every `period_s` until `stop` is set."""

    def run() -> None:
        while not stop.wait(period_s):
            release_free_heap()

    thread = threading.Thread(target=run, name="heap-trim", daemon=True)
    thread.start()
    return thread


def lower_python_threads(increment: int) -> int:
    """Lower every Python thread of this process by `increment` nice steps (capped at 19); returns
    how many threads were changed.

    Called once the zenoh session is open: zenoh's runtime threads (rx, tx, net, app) exist by
    then and keep their priority, and the threads Python starts later inherit the lower one from
    the thread that starts them. On Linux a nice value is per thread and raising it needs no
    privilege; elsewhere, or when the kernel refuses, nothing changes.
    """
    if increment <= 0 or not sys.platform.startswith("linux"):
        return 0
    changed = 0
    for thread in threading.enumerate():
        tid = thread.native_id
        if tid is None:
            continue
        try:
            now = os.getpriority(os.PRIO_PROCESS, tid)  # PRIO_PROCESS with a thread id: that thread only
            os.setpriority(os.PRIO_PROCESS, tid, min(19, now + increment))
        except OSError:  # the thread has just ended, or a sandbox forbids it
            continue
        changed += 1
    return changed


def setup_logging(name: str, verbose: bool = False) -> logging.Logger:
    """Log lines `HH:MM:SS NAME LEVEL message` on stderr, DEBUG with `verbose`, else INFO; the
    name tells the processes of one fleet apart in a shared terminal. Once per process."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
    return logging.getLogger(name)
