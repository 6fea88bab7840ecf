"""Process hygiene shared by every long-running command: signals, parent death, logging."""

from __future__ import annotations

import ctypes
import faulthandler
import logging
import math
import os
import signal
import sys
import threading
import time

# Set by `fleet launch` in the environment of every process it starts.
LAUNCHER_PID_ENV = "FLEET_LAUNCHER_PID"
_PR_SET_PDEATHSIG = 1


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
