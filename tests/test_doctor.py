"""`exoapp doctor` reports each check, fails on a broken weights file, and changes nothing."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from typer.testing import CliRunner

from exoapp.cli import app
from exoapp.doctor import (
    FAIL,
    OK,
    PREEMPTS_KERNEL,
    WARN,
    page_reporting,
    preempt_model,
    preemption_fix,
    run,
    timing_verdict,
)
from exoapp.runtime.clock import steal_share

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


def test_the_preemption_model_is_read_from_what_the_kernel_says() -> None:
    dyn = "#1 SMP PREEMPT_DYNAMIC Thu Jan 1 00:00:00 UTC 2026"
    assert preempt_model("#1 SMP PREEMPT_RT Thu Jan 1", realtime=None) == "rt"
    assert preempt_model(dyn, realtime="1\n") == "rt"
    assert preempt_model(dyn, debugfs="none voluntary (full) lazy\n") == "full"
    assert preempt_model(dyn, log="[    0.135952] Dynamic Preempt: none\n") == "none"
    assert preempt_model(dyn, log="nothing about it") is None  # dynamic, and it does not say
    assert preempt_model("#1 SMP PREEMPT Thu Jan 1") == "full"
    assert preempt_model("#1 SMP Thu Jan 1") == "none"
    # the debugfs choice wins over the boot log (the model can be changed after boot)
    assert preempt_model(dyn, debugfs="none (voluntary) full", log="Dynamic Preempt: full") == "voluntary"
    assert not PREEMPTS_KERNEL["none"] and PREEMPTS_KERNEL["full"] and PREEMPTS_KERNEL["rt"]


def test_a_dynamic_kernel_is_told_how_to_switch_without_a_reboot() -> None:
    switch = "echo full > /sys/kernel/debug/sched/preempt"
    assert switch in preemption_fix("#1 SMP PREEMPT_DYNAMIC Thu Jan 1")
    assert switch not in preemption_fix("#1 SMP Thu Jan 1")  # built without it: only a reboot helps
    assert "preempt=full" in preemption_fix("#1 SMP Thu Jan 1")


def test_the_hypervisors_share_is_steal_over_all_cpu_time() -> None:
    assert steal_share(10.0, 1000.0, 2) == 0.005
    assert steal_share(0.0, 1000.0, 2) == 0.0
    assert steal_share(None, 1000.0, 2) is None
    assert steal_share(1.0, 0.0, 2) is None


def test_doctor_reports_the_kernel_the_hypervisor_and_the_loop_timing(tmp_path: Path) -> None:
    checks = {c.name: c for c in run(ROOT, tmp_path / "s")}
    assert "missed deadlines" in checks["loop timing"].detail  # measured for 2 s, whatever it finds
    machine = (
        "CPU wake-up latency",
        "kernel preemption",
        "hypervisor",
        "host memory reclaim",
        "other sessions",
        "loop timing",
    )
    for name in machine:
        assert checks[name].status in (OK, WARN) and checks[name].detail
        assert checks[name].status == OK or checks[name].fix  # a warning says what to do


# /proc/interrupts of this project's VM (2 CPUs), cut to the balloon's lines and one other.
INTERRUPTS = """           CPU0       CPU1
 31:          0      10965 PCI-MSIX-0000:00:01.0   3-edge      virtio0-stats
 32:       5481          7 PCI-MSIX-0000:00:01.0   4-edge      virtio0-reporting_vq
 36:          0    2924033 PCI-MSIX-0000:00:02.0   1-edge      virtio1-req.0
LOC:   10539124   12189384   Local timer interrupts
"""


def test_the_memory_reclaim_check_counts_the_reports_and_reads_the_order() -> None:
    on = page_reporting(INTERRUPTS, "9\n")
    assert on.status == WARN and on.fix
    assert "5488 reports since boot" in on.detail and "order 9 and up" in on.detail
    assert page_reporting(INTERRUPTS, "10").status == WARN  # 4 MiB blocks are still reported
    assert page_reporting(INTERRUPTS, None).status == WARN  # the order unreadable: still on
    off = page_reporting(INTERRUPTS, "11\n")
    assert off.status == OK and "off" in off.detail
    no_queue = INTERRUPTS.replace("virtio0-reporting_vq", "virtio0-deflate")
    assert page_reporting(no_queue, "9").status == OK


def test_the_loop_timing_check_says_whether_a_realtime_session_would_stop() -> None:
    def bare(missed: int, in_a_row: int) -> dict[str, object]:
        return {
            "missed": missed,
            "miss_episodes": {"misses_per_episode_max": in_a_row},
            "late_s": {"p99": 2e-5},
        }

    quiet = timing_verdict(bare(0, 0), 20, 2.0, 1000.0)
    assert quiet.status == OK and "0 missed deadlines" in quiet.detail and not quiet.fix
    some = timing_verdict(bare(5, 3), 20, 2.0, 1000.0)
    assert some.status == WARN and "at most 3 in a row" in some.detail and some.fix
    stalls = timing_verdict(bare(300, 25), 20, 2.0, 1000.0)
    assert stalls.status == WARN and "25 in a row, which stops a realtime session" in stalls.detail
    assert "hypervisor" not in stalls.detail  # the steal not known: not guessed
    stolen = timing_verdict({**bare(300, 25), "steal_s": 0.08}, 20, 2.0, 1000.0)
    share = 0.08 / (2.0 * (os.cpu_count() or 1))
    assert f"the hypervisor took {share:.1%} of the CPU time meanwhile" in stolen.detail
