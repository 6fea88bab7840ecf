"""The `fleet` command in-process: usage errors, `-v` for every command, what `fleet keys` says."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from fleet.cli import EXIT_USAGE, main
from fleet.config import load_config
from fleet.runtime.zenoh_session import fleet_identities

REPO = Path(__file__).resolve().parents[2]
CONFIG = str(REPO / "configs" / "example1.toml")


def _garbage_recording(tmp_path: Path) -> str:
    path = tmp_path / "garbage.mcap"
    path.write_bytes(b"not an mcap file\n")
    return str(path)


def test_check_with_a_duration_shorter_than_one_step_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", CONFIG, "--duration", "0.01"]) == EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--duration" in err[0], err


def test_check_with_the_shortest_duration_works(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", CONFIG, "--duration", "0.05", "--json"]) in (0, 1)
    assert '"duration_s": 0.05' in capsys.readouterr().out


def test_a_failing_command_says_one_line_without_verbose(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plot", _garbage_recording(tmp_path), "-o", str(tmp_path / "x.png")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["fleet: ValueError: the recording holds no poses"], err


@pytest.mark.parametrize("flag", ["-v", "--verbose"])
def test_verbose_re_raises_for_a_command_that_sets_up_no_logging_of_its_own(tmp_path: Path, flag: str) -> None:
    with pytest.raises(ValueError, match="no poses"):
        main([flag, "plot", _garbage_recording(tmp_path), "-o", str(tmp_path / "x.png")])


def test_verbose_prints_the_traceback_from_the_shell(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "fleet", "-v", "plot", _garbage_recording(tmp_path), "-o", str(tmp_path / "x.png")],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert result.returncode == 1
    assert "Traceback (most recent call last)" in result.stderr and "no poses" in result.stderr


def test_keys_counts_the_identities_it_wrote(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    identities = len(fleet_identities(load_config(CONFIG)))
    assert main(["keys", CONFIG, "--out", str(tmp_path / "keys"), "--router-name", "fleet-router.local"]) == 0
    files = len(list((tmp_path / "keys").iterdir()))
    out = capsys.readouterr().out.strip()
    assert out == (
        f"keys: {files} files for fleet example1 in {tmp_path / 'keys'}: "
        f"a CA, {identities} identities, a MAVLink signing key"
    )
