"""Faults of the whole program: a full disk while writing a session."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from exoapp.sessions import readers

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def tiny_disk(tmp_path: Path) -> Iterator[Path]:
    """A 3 MB tmpfs: a session's Parquet and Rerun files fill it within seconds of fast sim."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
        check=False,
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, check=False)


def test_full_disk_stops_safely_with_one_clear_line(tiny_disk: Path) -> None:
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "exoapp.cli",
            "run",
            "--mode",
            "hold",
            "--duration",
            "120",
            "--fast",
            "--quiet",
            "--sessions",
            str(tiny_disk),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert res.returncode == 2, (res.stdout, res.stderr)
    err = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: "), res.stderr
    assert "disk is full" in err[0] or "No space left" in err[0], err
    assert "Traceback" not in res.stderr
    # What was written before the disk filled stays readable: a contiguous prefix of ticks.
    (session,) = [p for p in tiny_disk.iterdir() if p.is_dir()]
    table = readers.read_signals(session)
    ticks = table["tick"].to_numpy()
    assert len(ticks) > 1000 and np.array_equal(ticks, np.arange(len(ticks)))
