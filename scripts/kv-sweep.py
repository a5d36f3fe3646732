"""The SEA joints' vibration against the fast-term gain K_v of eq. (4).

At the paper's K_v = 1.1 the simulated SEA joints 3-5 vibrate at 15-35 Hz while they move: the
link swings against its spring about a steadier motor. This runs, for each K_v, the commands whose
figures the docs quote, with ``[controller] K_v = [k, k, k]`` in a config file:

* ``exoapp eval tracking --json``: Figure 14's sinusoid, no patient (it calibrates the friction
  first under the same config);
* ``exoapp eval mirroring --json``: Figure 18's UE-ADL trial, a mildly impaired patient, the
  diffusion predictor (it calibrates too);
* ``exoapp calibrate friction`` then ``exoapp run --mode transparent --fast --duration 15
  --option gamma0=0.5 --scenario transparent-stiffest``: the stiffest arm moving the robot.

Printed, one JSON line per K_v and session kind:

* ``rmse``: tracking: RMSE of q − q_d (deg, with compensation); mirroring: RMSE against the
  mirrored intention and the controller's RMSE of q − q_d (deg);
* ``ripple``: the RMS of the spring's deflection rate θ̇ − q̇ on joints 3-5 (rad/s) after the
  first second: in a smooth motion the deflection changes slowly, so this is the vibration;
* ``qd_max``: each joint's largest measured speed (rad/s; the safety limit is
  ``safety.qd_max_rad_s``, 2.0, 2.0, 2.5, 2.5, 3.0);
* transparent: ``tau_e_rms``, the interaction torque the person needs (N·m), and ``stopped_by``.

Usage: ``EXOAPP_UEADL=... python scripts/kv-sweep.py [K_V ...]`` (default 1.1 2 3 5). About
1.5 min of 2 cores per K_v.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from exoapp.sessions.readers import read_summary, signals_numpy

SKIP_S = 1.0  # the start transient


def exo(*args: str) -> str:
    cmd = [sys.executable, "-m", "exoapp.cli", *args]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        sys.exit(f"{' '.join(args[:3])} failed (exit {done.returncode}): {done.stderr.strip()[-800:]}")
    return done.stdout


def motion(session: Path) -> dict[str, Any]:
    sig = signals_numpy(session)
    keep = sig["t"] >= sig["t"][0] + SKIP_S
    return {
        "ripple": [
            round(float(np.sqrt(np.mean((sig[f"qd_{j}"] - sig[f"thetad_{j}"])[keep] ** 2))), 3)
            for j in (3, 4, 5)
        ],
        "qd_max": [round(float(np.abs(sig[f"qd_{j}"]).max()), 2) for j in range(1, 6)],
        "tau_e_rms": [round(float(np.sqrt(np.mean(sig[f"tau_e_{j}"][keep] ** 2))), 2) for j in range(1, 6)],
    }


def rounded(xs: list[float | None], nd: int = 3) -> list[float | None]:
    return [None if x is None else round(x, nd) for x in xs]


def main() -> None:
    kvs = [float(x) for x in sys.argv[1:]] or [1.1, 2.0, 3.0, 5.0]
    with tempfile.TemporaryDirectory(prefix="exoapp-kv-") as d:
        for kv in kvs:
            root = Path(d) / f"kv{kv:g}"
            root.mkdir()
            cfg = root / "kv.toml"
            cfg.write_text(f"[controller]\nK_v = [{kv}, {kv}, {kv}]\n", encoding="utf-8")

            tr = json.loads(
                exo(
                    "eval",
                    "tracking",
                    "--json",
                    "--quiet",
                    "--config",
                    str(cfg),
                    "--sessions",
                    str(root / "track"),
                )
            )
            m = motion(Path(tr["with_compensation"]["session"]))
            line = {"K_v": kv, "kind": "tracking", "rmse": rounded(tr["with_compensation"]["rmse_deg"])}
            print(json.dumps({**line, "ripple": m["ripple"], "qd_max": m["qd_max"]}), flush=True)

            mi = json.loads(
                exo(
                    "eval",
                    "mirroring",
                    "--json",
                    "--quiet",
                    "--config",
                    str(cfg),
                    "--sessions",
                    str(root / "mirror"),
                )
            )
            m = motion(Path(mi["session"]))
            line = {
                "K_v": kv,
                "kind": "mirroring",
                "rmse": rounded(mi["tracking_rmse_deg"], 2),
                "controller_rmse": rounded(mi["controller_rmse_deg"], 2),
                "stopped_by": mi["stopped_by"],
            }
            print(json.dumps({**line, "ripple": m["ripple"], "qd_max": m["qd_max"]}), flush=True)

            fric = root / "friction.toml"
            exo(
                "calibrate",
                "friction",
                "--backend",
                "sim",
                "--config",
                str(cfg),
                "--out",
                str(fric),
                "--sessions",
                str(root / "cal"),
            )
            tp = root / "transparent"
            run = ["run", "--mode", "transparent", "--fast", "--quiet", "--duration", "15"]
            run += ["--friction", str(fric), "--option", "gamma0=0.5", "--scenario", "transparent-stiffest"]
            exo(*run, "--config", str(cfg), "--sessions", str(tp))
            (session,) = [p for p in tp.iterdir() if p.is_dir()]
            line = {
                "K_v": kv,
                "kind": "transparent-stiffest",
                "stopped_by": read_summary(session)["stopped_by"],
            }
            print(json.dumps({**line, **motion(session)}), flush=True)


if __name__ == "__main__":
    main()
