"""`exoapp doctor` reports each check, fails on a broken weights file, and changes nothing."""

from __future__ import annotations

import shutil
from pathlib import Path

from typer.testing import CliRunner

from exoapp.cli import app
from exoapp.doctor import FAIL, OK, run

ROOT = Path(__file__).resolve().parents[1]


def test_doctor_passes_on_this_checkout(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["doctor", "--sessions", str(tmp_path / "s")])
    assert res.exit_code == 0, res.output
    assert "URDF" in res.output and "checks: 0 failed" in res.output


def test_a_corrupt_weights_file_is_a_failure_with_a_fix(tmp_path: Path) -> None:
    (tmp_path / "weights").mkdir()
    for f in (ROOT / "weights").glob("*.safetensors"):
        shutil.copy(f, tmp_path / "weights" / f.name)
    (tmp_path / "weights" / "detector.safetensors").write_bytes(b"not a safetensors file")
    before = {p.name: p.read_bytes() for p in (tmp_path / "weights").iterdir()}
    checks = {c.name: c for c in run(tmp_path, tmp_path / "s")}
    bad = checks["weights/detector.safetensors"]
    assert bad.status == FAIL and bad.fix
    assert checks["URDF"].status == OK
    assert {p.name: p.read_bytes() for p in (tmp_path / "weights").iterdir()} == before  # untouched
