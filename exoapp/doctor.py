"""``exoapp doctor``: is this machine ready to run sessions? Each check says what is wrong and how
to fix it; nothing is changed. Checks: Python and the libraries, the shipped weights (loaded the
way a session loads them), the generated URDF in both pinocchio and PyBullet, the UE-ADL dataset,
the sessions folder, real-time scheduling, and the CAN interfaces python-can offers."""

from __future__ import annotations

import importlib
import os
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

OK, WARN, FAIL = "ok", "warn", "FAIL"


@dataclass
class Check:
    name: str
    status: str
    detail: str
    fix: str = ""


def _versions() -> list[Check]:
    out = [Check("python", OK if sys.version_info >= (3, 11) else FAIL, sys.version.split()[0],
                 "" if sys.version_info >= (3, 11) else "use Python 3.11 or newer")]  # fmt: skip
    for mod, dist in (("numpy", "numpy"), ("scipy", "scipy"), ("torch", "torch"), ("pybullet", "pybullet"),
                      ("pinocchio", "pin"), ("piqp", "piqp"), ("can", "python-can"), ("rerun", "rerun-sdk"),
                      ("typer", "typer"), ("pyarrow", "pyarrow"), ("safetensors", "safetensors"),
                      ("cantools", "cantools")):  # fmt: skip
        try:
            m = importlib.import_module(mod)
            out.append(Check(dist, OK, str(getattr(m, "__version__", "installed"))))
        except Exception as e:
            out.append(Check(dist, FAIL, f"cannot import {mod}: {e}", f"pip install -e . (it needs {dist})"))
    return out


def _weights(root: Path) -> list[Check]:
    loaders: list[tuple[str, str, Callable[[Path], object]]] = []

    def pred(p: Path) -> object:
        from exoapp.predict.diffusion import IntentionPredictor

        return IntentionPredictor.load(p)

    def cnn(p: Path) -> object:
        from exoapp.predict.cnn_lstm import CnnLstmPredictor

        return CnnLstmPredictor.load(p)

    def det(p: Path) -> object:
        from exoapp.detect.live import load_scorer

        return load_scorer("diffusion", p)

    def vae(p: Path) -> object:
        from exoapp.detect.live import load_scorer

        return load_scorer("vae", p)

    loaders = [
        ("predictor.safetensors", "intention predictor", pred),
        ("cnn_lstm.safetensors", "CNN-LSTM", cnn),
        ("detector.safetensors", "anomaly detector", det),
        ("vae.safetensors", "VAE detector", vae),
    ]
    out = []
    for fname, what, load in loaders:
        p = root / "weights" / fname
        if not p.is_file():
            fix = "check out the repository's weights/ or retrain (docs/predictor.md, docs/detector.md)"
            out.append(Check(f"weights/{fname}", WARN, f"missing: no {what}", fix))
            continue
        try:
            load(p)
            out.append(Check(f"weights/{fname}", OK, f"{what} loads ({p.stat().st_size / 1e6:.1f} MB)"))
        except Exception as e:
            out.append(
                Check(f"weights/{fname}", FAIL, f"does not load: {e}", "restore it from git or retrain")
            )
    return out


def _urdf() -> Check:
    try:
        from exoapp.config import AppConfig
        from exoapp.robot.dynamics import Dynamics
        from exoapp.robot.urdf import generate_urdf

        r = AppConfig().robot
        text = generate_urdf(r.upper_arm_m, r.forearm_m)
        Dynamics.for_segments(r.upper_arm_m, r.forearm_m)
        import pybullet as p

        with tempfile.TemporaryDirectory() as d:
            f = Path(d) / "robot.urdf"
            f.write_text(text)
            cid = p.connect(p.DIRECT)
            try:
                body = p.loadURDF(str(f), flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
                n = p.getNumJoints(body, physicsClientId=cid)
            finally:
                p.disconnect(cid)
        return Check("URDF", OK, f"generated model loads in pinocchio and PyBullet ({n} joints)")
    except Exception as e:
        return Check("URDF", FAIL, f"the robot model does not load: {e}", "reinstall exoapp (urdf/ template)")


def _dataset() -> Check:
    from exoapp.data.ueadl import dataset_root, list_trials

    try:
        root = dataset_root()
        n = len(list_trials(root))
        return Check("UE-ADL dataset", OK, f"{root} ({n} trials)")
    except Exception as e:
        return Check("UE-ADL dataset", WARN, str(e), "needed to train and evaluate, not to run sessions")


def _sessions(folder: Path) -> Check:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder):
            pass
        import shutil

        free = shutil.disk_usage(folder).free / 2**30
        status = OK if free > 1.0 else WARN
        fix = "" if status == OK else "free disk space for the session recordings"
        return Check("sessions folder", status, f"{folder} writable, {free:.1f} GiB free", fix)
    except OSError as e:
        return Check("sessions folder", FAIL, f"{folder}: {e}", "choose a writable --sessions folder")


def _realtime() -> Check:
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
        os.sched_setscheduler(0, old[0], old[1])
        return Check("real-time priority", OK, "SCHED_FIFO allowed for the control thread")
    except (PermissionError, OSError, AttributeError) as e:
        fix = "grant CAP_SYS_NICE or an rtprio limit (docs/runtime.md); sessions run without it"
        return Check("real-time priority", WARN, f"SCHED_FIFO refused ({e})", fix)


def _can() -> Check:
    try:
        import can

        names = sorted(getattr(can.interfaces, "VALID_INTERFACES", []))
        import contextlib
        import io
        import logging

        found = []
        quiet = io.StringIO()
        level = logging.getLogger("can").level
        logging.getLogger("can").setLevel(logging.CRITICAL)  # drivers that are absent complain
        try:
            with contextlib.redirect_stdout(quiet), contextlib.redirect_stderr(quiet):
                configs = can.detect_available_configs()
            soft = ("virtual", "udp_multicast", "serial")  # always there: not a CAN adapter
            found = [
                f"{c.get('interface')}:{c.get('channel')}" for c in configs if c.get("interface") not in soft
            ]
        except Exception:
            found = []
        finally:
            logging.getLogger("can").setLevel(level)
        detail = f"python-can {can.__version__}; interfaces {', '.join(names[:8])}..."
        detail += f"; found {', '.join(found[:6])}" if found else "; no hardware interface found"
        fix = "" if found else "connect a CAN adapter for --backend can (or use --emulate)"
        return Check("CAN", OK if found else WARN, detail, fix)
    except Exception as e:
        return Check("CAN", FAIL, f"python-can: {e}", "pip install python-can")


def run(root: Path, sessions: Path) -> list[Check]:
    return [*_versions(), *_weights(root), _urdf(), _dataset(), _sessions(sessions), _realtime(), _can()]
