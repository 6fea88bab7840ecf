"""The `fleet` command in-process: usage errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from fleet.cli import EXIT_USAGE, main

REPO = Path(__file__).resolve().parents[2]
CONFIG = str(REPO / "configs" / "example1.toml")


def test_check_with_a_duration_shorter_than_one_step_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", CONFIG, "--duration", "0.01"]) == EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--duration" in err[0], err


def test_check_with_the_shortest_duration_works(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", CONFIG, "--duration", "0.05", "--json"]) in (0, 1)
    assert '"duration_s": 0.05' in capsys.readouterr().out
