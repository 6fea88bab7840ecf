"""Process hygiene shared by every long-running command: signals, parent death, logging."""

from __future__ import annotations

import ctypes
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
            signal.alarm(int(math.ceil(exit_after_s)) + 1)
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def _exit_now(after_s: float) -> None:
    sys.stderr.write(f"shutdown did not finish within {after_s:g} s of the signal; exiting now\n")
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


def setup_logging(name: str, verbose: bool = False) -> logging.Logger:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
    return logging.getLogger(name)


class RateLimitedLog:
    """Log a recurring problem at most once per `period_s`, with the count of those suppressed."""

    def __init__(self, log: logging.Logger, period_s: float = 5.0) -> None:
        self._log = log
        self._period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, topic: str, message: str, now_s: float) -> None:
        last = self._last.get(topic)
        if last is not None and now_s - last < self._period_s:
            self._suppressed[topic] = self._suppressed.get(topic, 0) + 1
            return
        suppressed = self._suppressed.pop(topic, 0)
        suffix = f" ({suppressed} more since last report)" if suppressed else ""
        self._log.warning("%s%s", message, suffix)
        self._last[topic] = now_s
