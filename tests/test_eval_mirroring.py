"""exoapp eval mirroring (exoapp/eval/mirroring.py): a short run, with a config for the session."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

from typer.testing import CliRunner

from exoapp.cli import app


def test_eval_mirroring_runs_its_session_under_the_given_config(tmp_path: Path, ueadl: Path) -> None:
    """The scenario plays a UE-ADL trial."""
    friction = tmp_path / "friction.toml"  # no compensation: skips the calibration run
    zeros = "".join(f"{k} = [0.0, 0.0, 0.0]\n" for k in ("abar", "bbar", "cbar"))
    friction.write_text("[friction]\n" + zeros)
    cfg = tmp_path / "detector.toml"
    cfg.write_text("[detector]\nenabled = true\n\n[recorder]\nrerun = false\n")
    args = ["eval", "mirroring", "--json", "--duration", "3", "--predictor", "forward"]
    args += ["--friction", str(friction), "--sessions", str(tmp_path / "s"), "--config", str(cfg)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)
    assert r["config"] == str(cfg) and r["status"] == "complete"
    # The detector ran: a score was computed and w(s) followed it (2 at s <= 0.25, 1 above 0.45).
    assert r["anomaly_score_mean"] is not None and math.isfinite(r["anomaly_score_mean"])
    assert r["anomaly_score_mean"] != 0.0 and 1.0 <= r["w_mean"] <= 2.0
    saved = tomllib.loads((Path(r["session"]) / "config.toml").read_text())
    assert saved["detector"]["enabled"] is True
