"""A recorder or viewer limits glibc's malloc arenas before its threads start (`limit_malloc_arenas`)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CHILD = """
import ctypes, sys, threading
from fleet.ops.process import limit_malloc_arenas
if sys.argv[1] == "limit":
    assert limit_malloc_arenas(2)
barrier = threading.Barrier(6)
def work():
    held = [b"x" * 600 for _ in range(2000)]  # above pymalloc's 512 bytes: from this thread's malloc arena
    barrier.wait()  # all at once, so that each wants an arena of its own
    barrier.wait()
    del held
threads = [threading.Thread(target=work) for _ in range(5)]
for t in threads: t.start()
barrier.wait()
ctypes.CDLL(None).malloc_stats()  # per arena, to stderr
barrier.wait()
for t in threads: t.join()
"""


def _arenas(mode: str) -> int:
    result = subprocess.run(
        [sys.executable, "-c", CHILD, mode], cwd=REPO, capture_output=True, text=True, timeout=60, check=True
    )
    return sum(1 for line in result.stderr.splitlines() if line.startswith("Arena "))


def test_a_watcher_makes_at_most_two_arenas_where_its_threads_would_make_one_each() -> None:
    unlimited, limited = _arenas("free"), _arenas("limit")
    assert unlimited > 2, f"threads at once made {unlimited} arenas: the test cannot tell a limit from none"
    assert limited <= 2, f"{limited} arenas with the limit"


TRIM_CHILD = """
import threading
from fleet.ops.process import release_free_heap

def rss_kb():
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith("VmRSS:"))

def work():
    held = [bytearray(600) for _ in range(200_000)]  # about 130 MB from this thread's arena
    kept = held[::100]  # one block in a hundred: the arena cannot shrink from its top
    del held
    before = rss_kb()
    trimmed = release_free_heap()
    print(before, rss_kb(), int(trimmed), len(kept))

thread = threading.Thread(target=work)
thread.start()
thread.join()
"""


def test_a_watcher_gives_back_the_free_pages_its_threads_leave_in_their_arenas() -> None:
    result = subprocess.run(
        [sys.executable, "-c", TRIM_CHILD], cwd=REPO, capture_output=True, text=True, timeout=60, check=True
    )
    before_kb, after_kb, trimmed, _ = (int(word) for word in result.stdout.split())
    assert trimmed, "malloc_trim gave nothing back"
    assert before_kb - after_kb > 50_000, f"RSS {before_kb} kB before the trim, {after_kb} kB after"
