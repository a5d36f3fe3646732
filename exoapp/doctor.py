"""``exoapp doctor``: is this machine ready to run sessions? Each check says what is wrong and how
to fix it; nothing is changed. Checks: Python and the libraries, the shipped weights (loaded the
way a session loads them), the generated URDF in both pinocchio and PyBullet, the UE-ADL dataset,
the sessions folder, real-time scheduling, the kernel's preemption model, the hypervisor's share
of the CPUs and whether the host takes back freed memory (what bounds the control loop's deadlines
on a virtual machine), a bare 1 kHz loop measured for 2 s (whether the machine holds the deadlines
now), and the CAN interfaces python-can offers."""

from __future__ import annotations

import importlib
import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from exoapp.runtime.clock import hold_cpu_latency, machine_steal_s, steal_share
from exoapp.versions import DEPENDENCIES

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
    for mod, dist in DEPENDENCIES:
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


def _cpu_latency() -> Check:
    from exoapp.config import AppConfig

    want = AppConfig().loop.cpu_latency_us
    with hold_cpu_latency(want) as hold:
        pass
    if hold.max_us is None:
        return Check("CPU wake-up latency", OK, "no request configured (loop.cpu_latency_us = -1)")
    if hold.held:
        detail = f"{want} us can be held during realtime sessions (/dev/cpu_dma_latency)"
        return Check("CPU wake-up latency", OK, detail)
    fix = "run as root or give the user write access to /dev/cpu_dma_latency (docs/runtime.md)"
    return Check("CPU wake-up latency", WARN, f"request refused ({hold.error}); idle CPUs may halt", fix)


# The kernel's preemption models, as Linux names them, and whether each preempts kernel code: with
# "none" or "voluntary" a SCHED_FIFO control thread that wakes on a CPU where another process is
# inside a system call waits until that call yields (docs/runtime.md, "Missed deadlines").
PREEMPTS_KERNEL = {"rt": True, "full": True, "lazy": True, "voluntary": False, "none": False}


def preempt_model(
    version: str, *, realtime: str | None = None, debugfs: str | None = None, log: str | None = None
) -> str | None:
    """The preemption model from what the kernel says of itself: ``/sys/kernel/realtime``
    (``realtime``), the debugfs choice list such as "none voluntary (full) lazy" (``debugfs``),
    the boot log's "Dynamic Preempt: none" (``log``) and ``uname -v`` (``version``). None when
    a PREEMPT_DYNAMIC kernel does not say which model it runs."""
    if (realtime or "").strip() == "1" or "PREEMPT_RT" in version:
        return "rt"
    if debugfs and (m := re.search(r"\((\w+)\)", debugfs)):
        return m.group(1)
    if log and (m := re.search(r"Dynamic Preempt: (\w+)", log)):
        return m.group(1)
    if "PREEMPT_DYNAMIC" in version:
        return None
    if re.search(r"\bPREEMPT\b", version):
        return "full"
    return "none"  # built without preemption (or with voluntary preemption only)


def _read(path: str) -> str | None:
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except OSError:
        return None


def _boot_log() -> str | None:
    try:  # dmesg may be restricted (kernel.dmesg_restrict): then the model stays unknown
        out = subprocess.run(["dmesg"], capture_output=True, text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def preemption_fix(version: str) -> str:
    """What to do about a kernel that does not preempt kernel code (``uname -v``: ``version``)."""
    fix = (
        "for sessions with patients, boot with preempt=full (a PREEMPT_DYNAMIC kernel) "
        "or run a PREEMPT_RT kernel (docs/runtime.md)"
    )
    if "PREEMPT_DYNAMIC" in version:  # switchable until the next boot, where debugfs allows it
        fix += "; this kernel can also switch now, as root: echo full > /sys/kernel/debug/sched/preempt"
    return fix


def _preemption() -> Check:
    version = os.uname().version
    model = preempt_model(
        version,
        realtime=_read("/sys/kernel/realtime"),
        debugfs=_read("/sys/kernel/debug/sched/preempt"),
        log=None if "PREEMPT_DYNAMIC" not in version else _boot_log(),
    )
    fix = preemption_fix(version)
    if model is None:
        return Check("kernel preemption", WARN, f"PREEMPT_DYNAMIC, model not readable ({version})", fix)
    if PREEMPTS_KERNEL.get(model, False):
        return Check("kernel preemption", OK, f"{model}: kernel code is preempted for the control thread")
    detail = f"{model}: kernel code is not preempted; the control thread can wait for others' system calls"
    return Check("kernel preemption", WARN, detail, fix)


def _hypervisor() -> Check:
    up = _read("/proc/uptime")
    share = steal_share(machine_steal_s(), float(up.split()[0]) if up else 0.0, os.cpu_count() or 0)
    if share is None:
        return Check("hypervisor", OK, "no steal time reported (not a virtual machine, or not counted)")
    if share == 0.0:
        return Check("hypervisor", OK, "no CPU time taken by a hypervisor since boot")
    detail = (
        f"a virtual machine: the hypervisor took {share:.2%} of the CPU time since boot; "
        "time it takes stalls the control loop; no priority inside the machine wins it back, "
        "though CPUs that poll rather than halt (loop.cpu_latency_us = 0) lose less"
    )
    fix = "run sessions with patients on a dedicated machine; exoapp bench reports the steal per run"
    return Check("hypervisor", WARN, detail, fix)


# Free page reporting hands free blocks of page_reporting_order and above back to the host; 10 is
# the largest block order of x86-64 with 4 KiB pages (4 MiB blocks), so a higher setting reports
# nothing.
LARGEST_ORDER = 10


def reporting_interrupts(interrupts: str) -> int | None:
    """The interrupts of a balloon's free page reporting queue, all CPUs, from the text of
    ``/proc/interrupts`` (one per report the host has answered); None where there is no queue."""
    counts = [
        sum(int(x) for x in line.split()[1:] if x.isdigit())
        for line in interrupts.splitlines()
        if line.rstrip().endswith("reporting_vq")
    ]
    return sum(counts) if counts else None


def page_reporting(interrupts: str, order: str | None) -> Check:
    """Whether the host reclaims the memory this machine frees (virtio-balloon free page
    reporting), from ``/proc/interrupts`` and ``page_reporting_order``: each report stalled a bare
    loop on this project's VM by 6-17 ms (scripts/page-reporting-vs-stalls.py)."""
    name = "host memory reclaim"
    n = reporting_interrupts(interrupts)
    if n is None:
        return Check(name, OK, "no free page reporting: the host does not take back freed memory")
    level = int(order) if order is not None and order.strip().isdigit() else None
    if level is not None and level > LARGEST_ORDER:
        return Check(name, OK, f"free page reporting present, off (page_reporting_order {level})")
    blocks = f"blocks of order {level} and up" if level is not None else "freed blocks"
    detail = (
        f"the host takes back {blocks} this machine frees (virtio-balloon free page reporting, "
        f"{n} reports since boot); each report can stall the control loop for milliseconds, "
        "so programs that free memory during a session stall it"
    )
    fix = (
        "run sessions with patients on a dedicated machine; on this one, close other programs, "
        "or raise /sys/module/page_reporting/parameters/page_reporting_order (docs/runtime.md)"
    )
    return Check(name, WARN, detail, fix)


def _page_reporting() -> Check:
    return page_reporting(
        _read("/proc/interrupts") or "", _read("/sys/module/page_reporting/parameters/page_reporting_order")
    )


def timing_verdict(bare: dict[str, Any], overrun_burst: int, duration_s: float, rate_hz: float) -> Check:
    """What a bare 1 kHz loop measured now says about a ``--realtime`` session on this machine."""
    missed = int(bare["missed"])
    run = int(bare["miss_episodes"]["misses_per_episode_max"])
    p99_us = bare["late_s"]["p99"] * 1e6
    us = bare.get("cpu_latency_us")
    held = "" if us is None else f", CPU wake-up latency held at {us} us"
    detail = (
        f"a bare loop at {rate_hz:.0f} Hz for {duration_s:.0f} s, the control thread's scheduler and "
        f"priority{held}: {missed} missed deadlines, lateness p99 {p99_us:.0f} us"
    )
    share = steal_share(bare.get("steal_s"), duration_s)  # what no priority here wins back
    stolen = "" if share is None else f"; the hypervisor took {share:.1%} of the CPU time meanwhile"
    if missed == 0:
        return Check("loop timing", OK, detail + stolen)
    fix = (
        "rerun when the machine is quiet; run sessions with patients on a dedicated machine (docs/runtime.md)"
    )
    if run >= overrun_burst:
        detail += f"; {run} in a row, which stops a realtime session (loop.overrun_burst = {overrun_burst})"
    else:
        detail += f", at most {run} in a row (a realtime session stops at {overrun_burst})"
    return Check("loop timing", WARN, detail + stolen, fix)


def _other_sessions() -> Check:
    """Another session's load is in every timing figure measured beside it (the one below too)."""
    from exoapp.runtime.cpu import other_sessions

    pids = other_sessions()
    if not pids:
        return Check("other sessions", OK, "no other exoapp session is running on this machine")
    which = ", ".join(map(str, pids))
    return Check(
        "other sessions",
        WARN,
        f"exoapp sessions are running on this machine now (process {which}); the loop timing below"
        " measures the machine with their load",
        "let them end before measuring, and run one session at a time",
    )


def _timing(duration_s: float = 2.0) -> Check:
    """Measured, not inferred: steal and preemption say what can stall the loop, this says whether
    it stalls now. Nothing else of this process runs meanwhile, so it is the best a session could
    do (another session running beside it is the check before this one)."""
    from exoapp.bench import control_bare_loop
    from exoapp.config import AppConfig

    loop = AppConfig().loop
    bare = control_bare_loop(duration_s)
    return timing_verdict(bare, loop.overrun_burst, duration_s, loop.rate_hz)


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
    machine = [_sessions(sessions), _realtime(), _cpu_latency(), _preemption(), _hypervisor()]
    machine += [_page_reporting(), _other_sessions(), _timing(), _can()]
    return [*_versions(), *_weights(root), _urdf(), _dataset(), *machine]
