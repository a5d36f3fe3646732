"""`exoapp bench`: every figure the bench issue asks for is reported, and the miss grouping is right.

The figures' values are machine facts, measured and reported, not asserted (DEVELOPERS.md): these
tests check that each one is there, is a number where it must be, and lands in the history file.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from exoapp.bench import (
    HOST_BUSY_SHARE,
    _miss_figures,
    bare_best,
    held_deadlines,
    host_busy_warning,
    host_now,
    measured_alone,
    miss_episodes,
    table,
    targets,
)
from exoapp.cli import app
from exoapp.config import NO_OVERRUN_STOP
from exoapp.runtime.clock import (
    MissTrace,
    _busy_ticks,
    _steal_ticks,
    machine_busy_s,
    machine_steal_s,
    steal_share,
)

STEAL_REPORTED = machine_steal_s() is not None  # Linux's /proc/stat

COMPONENTS = (
    "simulation_step",
    "dynamics_M_C_g",
    "controller_tick",
    "safety_layer",
    "controller_safety_dynamics",
    "logging_per_tick",
    "refinement_qp",
    "predictor_32_samples",
    "detector_score",
)
TARGETS = (
    "late_p99_ratio_max_2",
    "missed_beyond_bare_0",
    "controller_safety_dynamics_p99_us_max_150",
    "controller_safety_dynamics_in_loop_p99_us_max_150",
    "refinement_qp_p99_us_max_1000",
    "predictor_p99_us_max_10000",
    "detector_p99_us_max_10000",
    "fast_rtf_without_models_min_10",
    "memory_flat",
)


def _number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def test_miss_episodes_groups_a_stall_and_times_the_gaps() -> None:
    late = np.zeros(5000)
    late[[100, 101]] = 1.2e-3  # one stall: two late ticks
    late[1150] = 0.9e-3
    late[[2200, 2201, 2202]] = 2e-3
    late[3000] = 0.4e-3  # late, but by less than half a period: not a miss
    ep = miss_episodes(late, 1e-3)
    assert ep == {"episodes": 3, "misses_per_episode_max": 3, "median_spacing_s": 1.05}
    assert miss_episodes(np.zeros(10), 1e-3)["episodes"] == 0
    assert miss_episodes(late[:500], 1e-3) == {
        "episodes": 1,
        "misses_per_episode_max": 2,
        "median_spacing_s": None,
    }


def test_bench_json_reports_every_figure(tmp_path: Path, ueadl: Path) -> None:  # mirror-ueadl: a UE-ADL trial
    history = tmp_path / "history.jsonl"
    args = ["--json", "--duration", "2", "--memory-duration", "3", "--fast-duration", "3"]
    res = CliRunner().invoke(app, ["bench", *args, "--history", str(history)])
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    # which code was measured (a git checkout names its commit)
    if (Path(__file__).resolve().parents[1] / ".git").exists():
        assert re.fullmatch(r"[0-9a-f]{7,40}(\+dirty)?", r["commit"] or ""), r["commit"]
    # 1. the control loop and the bare loops before and after it, in the same run
    for name in ("exoapp", "bare", "bare_after"):
        lo = r["loop"][name]
        assert all(_number(lo["late_s"][k]) for k in ("p50", "p99", "p99_9", "max")), lo
        assert isinstance(lo["missed"], int) and lo["miss_episodes"]["episodes"] <= lo["missed"]
        assert lo["missed_late_s"] >= 0.5e-3 * lo["missed"]
        st = lo["stalls"]  # one by one: as many as the episodes, their misses adding up to all
        assert len(st["first_tick"]) == len(st["misses"]) == lo["miss_episodes"]["episodes"]
        assert sum(st["misses"]) == lo["missed"] and st["first_tick"] == sorted(st["first_tick"])
        assert len(st["worst_late_s"]) == len(st["misses"]) and all(w > 0.5e-3 for w in st["worst_late_s"])
        assert len(st["misses"]) <= lo["held"] <= lo["missed"]  # each stall passed one deadline at least
        assert lo["run_delay_s"] is None or lo["run_delay_s"] >= 0.0
        if STEAL_REPORTED:  # the hypervisor's share over the loop (/proc/stat), on Linux
            # at most the loop's 2 s on every CPU, with room for the 10 ms resolution
            assert _number(lo["steal_s"]) and 0.0 <= lo["steal_s"] <= 2.1 * (os.cpu_count() or 1)
    loaded = r["loop"]["bare_under_load"]  # beside a --fast session of the same workload
    assert "note" not in loaded, loaded.get("note")
    assert loaded["ticks"] == 2000 and _number(loaded["late_s"]["p99"]) and "--fast" in loaded["load"]
    assert r["loop"]["missed_beyond_bare_under_load"] == r["loop"]["exoapp"]["missed"] - loaded["missed"]
    # the targets themselves stay against the idle bare loops, the better of the two per figure
    ex, before, after = r["loop"]["exoapp"], r["loop"]["bare"], r["loop"]["bare_after"]
    assert r["loop"]["bare_best"] == bare_best(before, after)
    fewest_missed = min(before["missed"], after["missed"])
    assert r["targets"]["missed_beyond_bare_0"]["value"] == ex["missed"] - fewest_missed
    fewest_p99 = min(before["late_s"]["p99"], after["late_s"]["p99"])
    assert r["targets"]["late_p99_ratio_max_2"]["value"] == pytest.approx(ex["late_s"]["p99"] / fewest_p99)
    # 2 s, and the release that lowers the arm after the planned end (docs/safety.md)
    assert ex["ticks"] >= 2000 and sum(ex["tick_s_histogram"]["counts"]) == ex["ticks"]
    assert ex["overrun_burst"] == NO_OVERRUN_STOP["loop"]["overrun_burst"] == 1000  # its config.toml
    assert ex["models"] == {"predictor": "diffusion", "detector": "diffusion"}
    # where the session's CPU went: the planner and the detector in their processes, by name
    assert {"control", "mirror-plan", "detector", "recorder"} <= set(ex["cpu_share"]), ex["cpu_share"]
    # controller + safety + dynamics as the loop ran them: inside the tick, and the in-loop target
    cu = ex["ctrl_us"]
    assert all(_number(cu[k]) for k in ("p50", "p99", "p99_9", "max")) and 0 < cu["p50"] <= cu["p99"]
    assert r["targets"]["controller_safety_dynamics_in_loop_p99_us_max_150"]["value"] == cu["p99"]
    assert _number(r["loop"]["late_p99_ratio"])
    # 2. component costs
    for k in COMPONENTS:
        assert _number(r["components"][k]["p50_us"]) and _number(r["components"][k]["p99_us"]), k
        assert r["components"][k]["p50_us"] <= r["components"][k]["p99_us"], k
    cm = r["components_machine"]  # what else ran meanwhile
    assert cm["wall_s"] > 0 and 0 < cm["own_cpu_s"] <= cm["wall_s"] * (os.cpu_count() or 1) + 0.1
    if STEAL_REPORTED:  # /proc/stat: the rest of the machine, 10 ms resolution per CPU
        assert (
            _number(cm["others_cpu_s"]) and cm["others_cpu_s"] <= cm["wall_s"] * (os.cpu_count() or 1) + 0.1
        )
    # 3. simulation speed, with and without the models
    assert r["fast"]["session_s"] == 3.0 and _number(r["fast"]["realtime_factor_without_models"])
    assert not STEAL_REPORTED or r["fast"]["steal_s_without_models"] >= 0.0
    assert r["fast"]["machine_without_models"]["wall_s"] > 0  # what else ran meanwhile
    assert _number(r["fast"]["realtime_factor_with_models"])
    # 4. CAN: the load per bus and the round trip per device
    assert r["can"]["bus_load"] and all(_number(b["worst"]) for b in r["can"]["bus_load"].values())
    assert {"joint1", "joint5"} <= set(r["can"]["round_trip_s"])
    # 5. memory
    assert _number(r["memory"]["peak_rss_MB"]) and r["memory"]["peak_rss_MB"] > 50
    # by process and kind of page: the control process and its recorder, each sampled as it ran
    parts = r["memory"]["parts"]
    assert {"control anon", "control file", "exo-recorder anon"} <= set(parts), parts
    assert sum(v["end_MB"] for v in parts.values()) == pytest.approx(r["memory"]["rss_end_MB"], abs=1.0)
    # the targets table names every target, with the measured value beside it
    for k in TARGETS:
        assert r["targets"][k]["met"] in (True, False), k
    # a 3 s session is no 10-minute report: said so, not guessed
    assert r["targets"]["report_10min_build_s_max_10"]["met"] is None
    lines = history.read_text(encoding="utf-8").splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["targets"] == r["targets"]
    # the readable table of the same result (what `exoapp bench` prints without --json)
    text = table(r, None)
    assert "--fast real-time factor (hold, no models, 3 s)" in text
    assert "by process and kind of page, MB/min (end MB): " in text and "exo-recorder anon" in text
    assert "exoapp's session used CPU (of one core): " in text and "mirror-plan" in text
    assert "bare loop before it" in text and "bare loop after it" in text
    assert "the targets compare exoapp with the bare loops' best" in text
    # the detector's target is one score; the live detector also computes its gradient: shown too
    g = r["components"]["detector_score"].get("score_and_grad")
    gradient_row = [ln for ln in text.splitlines() if "with its gradient (live)" in ln]
    if g is None:  # no weights: a note instead
        assert not gradient_row
    else:
        assert len(gradient_row) == 1 and f"{g['p99_us']:.1f}" in gradient_row[0]
    for d in (ex, before, after, loaded):  # the hypervisor's share of the CPU time over each loop
        assert d["steal_share"] == steal_share(d["steal_s"], d["ticks"] / 1000.0)
    said = "so their p99 figures measure the host, not the code"
    assert (said in text) == any(
        d["steal_share"] > 0.01 for d in (ex, before, after, loaded) if d["steal_share"]
    )
    quiet = {
        k: {**d, "steal_share": 0.0} for k, d in r["loop"].items() if isinstance(d, dict) and "ticks" in d
    }
    host = {**r, "loop": {**r["loop"], **quiet}}
    assert said not in table(host, None)
    host["loop"]["bare_after"] = {**after, "steal_s": 1.8, "steal_share": 0.015}
    assert "more than 1 % of the CPU time during: bare loop after it; more of" in table(host, None)
    assert ("stopped safely on its own" in text) == (ex["stopped_by"] != "end of session")
    # another exoapp session on the machine meanwhile: in the JSON and at the table's head
    assert isinstance(r["other_sessions"], list)
    assert ("every figure below includes their load" in text) == bool(r["other_sessions"])
    crowded = table({**r, "other_sessions": [4242]}, None).splitlines()
    assert "(process 4242)" in crowded[1] and "includes their load" in crowded[2]
    # the host's steal in the seconds before the bench: in the JSON, and a warning when it was busy
    assert r["host_before"]["seconds"] > 0
    assert ("rerun when it is quiet" in text) == ((r["host_before"]["steal_share"] or 0.0) > HOST_BUSY_SHARE)
    busy = table({**r, "host_before": {"seconds": 5.0, "steal_s": 0.1, "steal_share": 0.01}}, None)
    assert "took 1.00% of this machine's CPU time in 5 s of waiting" in busy.splitlines()[1]
    early = {**ex, "stopped_by": "the planner stopped", "ticks": 900}
    stopped = {**r, "loop": {**r["loop"], "exoapp": early}}
    assert "stopped safely on its own (the planner stopped) after 900 ticks" in table(stopped, None)
    # ... and its loop targets are not measured: 900 ticks are not the minute they are set for
    cut = targets(stopped)
    for k in (
        "late_p99_ratio_max_2",
        "missed_beyond_bare_0",
        "controller_safety_dynamics_in_loop_p99_us_max_150",
    ):
        assert cut[k]["met"] is None and "stopped after 900 ticks (the planner stopped)" in cut[k]["why"]
        assert cut[k]["value"] == r["targets"][k]["value"]  # the figure itself still reported
    assert cut["refinement_qp_p99_us_max_1000"] == r["targets"]["refinement_qp_p99_us_max_1000"]
    assert "not measured (the realtime session stopped after 900 ticks" in table(
        {**stopped, "targets": cut}, None
    )


def test_the_targets_take_each_figure_from_the_quieter_bare_loop() -> None:
    # A host that takes the CPU away during one bare loop must not meet the targets for exoapp:
    # runs I and L had a bare loop worse than exoapp's own (docs/bench.md).
    def loop(p99_s: float, missed: int) -> dict[str, Any]:
        return {"late_s": {"p99": p99_s}, "missed": missed}

    assert steal_share(1.2, 60.0, n_cpus=2) == pytest.approx(0.01) and steal_share(None, 60.0) is None
    best = bare_best(loop(5e-6, 30), loop(9e-6, 2))
    assert best == {"late_p99_s": 5e-6, "late_p99_from": "before", "missed": 2, "missed_from": "after"}
    best = bare_best(loop(1.4e-3, 1893), loop(3e-6, 0))  # the first loop in a minute of steal
    assert best == {"late_p99_s": 3e-6, "late_p99_from": "after", "missed": 0, "missed_from": "after"}
    assert bare_best(loop(4e-6, 1), loop(4e-6, 1))["missed_from"] == "before"  # a tie: the first


def test_the_host_is_looked_at_before_the_bench_begins() -> None:
    got = host_now(0.2)
    assert got["seconds"] == 0.2
    if got["steal_s"] is not None:  # a virtual machine: its steal over the wait, all CPUs
        assert 0.0 <= got["steal_s"] <= 0.2 * (os.cpu_count() or 1) + 0.02
        assert got["steal_share"] == steal_share(got["steal_s"], 0.2)
    quiet = {"seconds": 5.0, "steal_s": 0.0, "steal_share": 0.0}
    assert host_busy_warning(quiet) is None and host_busy_warning(None) is None
    assert host_busy_warning({**quiet, "steal_share": None}) is None  # not a VM, or no steal column
    assert host_busy_warning({**quiet, "steal_share": HOST_BUSY_SHARE}) is None
    warned = host_busy_warning({**quiet, "steal_s": 0.07, "steal_share": 0.007})
    assert warned is not None and "0.70%" in warned and "under 0.25%" in warned


def _held_then_caught_up(n: int, hold_at: int, hold_s: float, work_s: float, dt: float = 1e-3) -> np.ndarray:
    """The lateness of each tick of an absolute schedule whose loop is held ``hold_s`` at tick
    ``hold_at`` and then runs its late ticks back to back, each taking ``work_s``."""
    late, t = np.zeros(n), 0.0  # t: when the loop is free to start the next tick
    for k in range(n):
        wake = max(k * dt, t) + (hold_s if k == hold_at else 0.0)
        late[k] = wake - k * dt
        t = wake + work_s
    return late


def test_a_hold_costs_a_working_loop_more_misses_than_the_deadlines_it_passed() -> None:
    # The same 6.7 ms hold: a loop with no work misses the 7 deadlines that passed (6.7, 5.7 ...
    # 0.7 ms late); one whose ticks take 0.25 ms pays back 0.75 ms a period and misses 9.
    idle = _miss_figures(_held_then_caught_up(100, 40, 6.7e-3, 0.0), 1e-3)
    busy = _miss_figures(_held_then_caught_up(100, 40, 6.7e-3, 0.25e-3), 1e-3)
    assert int(np.sum(_held_then_caught_up(100, 40, 6.7e-3, 0.0) > 0.5e-3)) == 7
    assert idle["held"] == 7 and idle["stalls"]["misses"] == [7]
    assert busy["held"] == 7 and busy["stalls"]["misses"] == [math.ceil((6.7 - 0.5) / 0.75)] == [9]
    assert idle["stalls"]["worst_late_s"] == pytest.approx([6.7e-3]) == busy["stalls"]["worst_late_s"]
    assert idle["stalls"]["first_tick"] == busy["stalls"]["first_tick"] == [40]
    # a loop cut short in the middle of a stall passed no more deadlines than it ticked
    assert held_deadlines(np.array([6.7e-3]), np.array([3]), 1e-3) == 3
    assert held_deadlines(np.zeros(0), np.zeros(0, dtype=int), 1e-3) == 0
    assert _miss_figures(np.zeros(50), 1e-3)["held"] == 0
    # worst 1.5 periods late: the tick after it wakes exactly half a period late, not a miss
    assert held_deadlines(np.array([1.5e-3]), np.array([5]), 1e-3) == 1


def test_bare_loop_that_works_longer_than_its_period_misses_nearly_every_deadline() -> None:
    from exoapp.bench import bare_loop

    t = time.perf_counter()
    b = bare_loop(0.1, work_s=1.5e-3)  # each tick 0.5 ms later than the one before
    assert b["work_s"] == 1.5e-3 and b["ticks"] == 100
    assert t < b["t0_s"] < time.perf_counter() - 0.1  # tick 0's deadline, on the loop's clock
    assert b["missed"] >= 98 and b["late_s"]["max"] >= 45e-3
    assert 0 < b["held"] <= b["missed"]


def test_bare_loop_traces_its_misses_when_asked() -> None:
    from exoapp.bench import bare_loop

    plain = bare_loop(0.3)
    assert plain["miss_trace"] is None and plain["ticks"] == 300
    traced = bare_loop(0.3, trace_cpu_wait=True)
    tr = traced["miss_trace"]
    assert tr is not None and tr["misses"] == traced["missed"] and 0 <= tr["cpu_bound"] <= tr["misses"]
    assert len(tr["first"]) == min(tr["misses"], MissTrace.KEEP)


def test_loop_brief_gives_a_bare_loops_figures_in_the_scripts_units() -> None:
    from exoapp.bench import loop_brief

    b = {
        "missed": 3,
        "late_s": {"p99": 12.34e-6, "max": 4.5678e-3},
        "steal_s": 0.126,
        "cpu_latency_us": 0,
    }
    assert loop_brief(b) == {
        "missed": 3,
        "late_p99_us": 12.3,
        "late_max_us": 4568,
        "steal_s": 0.13,
        "cpu_latency_us": 0,
    }
    assert loop_brief({**b, "steal_s": None, "cpu_latency_us": None})["steal_s"] is None


def test_bare_loop_holds_the_cpu_latency_request_it_is_given(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import struct

    import exoapp.runtime.clock as clock_mod
    from exoapp.bench import bare_loop

    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    monkeypatch.setattr(clock_mod, "CPU_LATENCY_DEVICE", dev)
    held = bare_loop(0.05, cpu_latency_us=3)
    assert held["cpu_latency_us"] == 3 and held["cpu_latency_error"] is None
    assert dev.read_bytes() == struct.pack("=i", 3)
    assert bare_loop(0.05)["cpu_latency_us"] is None  # -1: no request
    dev.unlink()
    refused = bare_loop(0.05, cpu_latency_us=0)
    assert refused["cpu_latency_us"] is None and "cannot open" in refused["cpu_latency_error"]


def test_steal_is_read_from_the_all_cpus_line_of_proc_stat() -> None:
    stat = (
        b"cpu  3802683 600317 351751 4312777 24633 0 5008 9032 0 0\n"
        b"cpu0 1901341 300158 175875 2156388 12316 0 2504 7000 0 0\n"
        b"cpu1 1901342 300159 175876 2156389 12317 0 2504 2032 0 0\n"
    )
    assert _steal_ticks(stat) == 9032  # the 8th figure of "cpu", not of a single CPU's line
    assert _busy_ticks(stat) == 3802683 + 600317 + 351751 + 0 + 5008  # user nice system irq softirq


def test_measured_alone_sees_another_process_busy() -> None:
    """The components' "what else ran" figure: near zero on a quiet machine (no assertion: the
    machine is shared), and at least most of the wall time while another process spins."""
    if machine_busy_s() is None:
        pytest.skip("no /proc/stat")
    spin = subprocess.Popen(
        [sys.executable, "-c", "import time\nt = time.time() + 5\nwhile time.time() < t: pass"]
    )
    try:
        time.sleep(0.3)
        out, m = measured_alone(lambda: {"slept": time.sleep(1.0)})
    finally:
        spin.kill()
        spin.wait()
    assert "slept" in out and m["wall_s"] >= 1.0 and m["own_cpu_s"] < 0.2
    assert m["others_cpu_s"] >= 0.6  # the spinner had a core for the whole second


def test_memory_figures_give_the_peak_of_a_session_too_short_for_a_slope() -> None:
    from exoapp.bench import memory_figures

    mb = 2**20
    few = memory_figures([(0.5, 700 * mb), (1.0, 720 * mb)], 3.0)
    assert few["peak_rss_MB"] == 720.0 and few["growth_MB_per_min"] is None and few["flat"] is None
    assert memory_figures([], 3.0)["peak_rss_MB"] is None
    steady = memory_figures([(0.5 * i, 700 * mb) for i in range(1, 9)], 4.0)
    assert steady["peak_rss_MB"] == 700.0 and steady["growth_MB_per_min"] == pytest.approx(0.0, abs=1e-9)
    assert steady["flat"] is True
    growing = memory_figures([(0.5 * i, (700 + 10 * i) * mb) for i in range(1, 9)], 4.0)
    assert growing["growth_MB_per_min"] == pytest.approx(1200.0) and growing["flat"] is False


def test_memory_figures_say_which_part_grew() -> None:
    from exoapp.bench import memory_figures

    mb = 2**20
    # The control process's heap grows 2 MB a sample, its mapped files shrink 1, the recorder's
    # heap stays put: the parts' slopes are those, and they sum to the total's.
    samples = []
    for i in range(1, 13):
        parts = {"control anon": (400 + 2 * i) * mb, "control file": (300 - i) * mb}
        parts["exo-recorder anon"] = 100 * mb
        samples.append((0.5 * i, sum(parts.values()), parts))
    m = memory_figures(samples, 6.0)
    g = {k: v["growth_MB_per_min"] for k, v in m["parts"].items()}
    assert g["control anon"] == pytest.approx(240.0) and g["control file"] == pytest.approx(-120.0)
    assert g["exo-recorder anon"] == pytest.approx(0.0, abs=1e-9)
    assert sum(g.values()) == pytest.approx(m["growth_MB_per_min"]) == pytest.approx(120.0)
    assert m["parts"]["control file"]["end_MB"] == 288.0
    # A process that appears late counts 0 before it does; samples without parts give none.
    samples[0][2].pop("exo-recorder anon")
    assert memory_figures(samples, 6.0)["parts"]["exo-recorder anon"]["end_MB"] == 100.0
    assert "parts" not in memory_figures([(0.5 * i, 700 * mb) for i in range(1, 9)], 4.0)
    # The recorder exits as the session ends: samples read after that are no growth, left out.
    steady = [
        (0.5 * i, 500 * mb, {"control anon": 400 * mb, "exo-recorder anon": 100 * mb}) for i in range(1, 13)
    ]
    gone = [
        (6.5, 400 * mb, {"control anon": 400 * mb, "exo-recorder anon": 0}),
        (7.0, 400 * mb, {"control anon": 400 * mb}),
    ]
    m = memory_figures(steady + gone, 7.0)
    assert m["samples_after_exit"] == 2 and m["rss_end_MB"] == 500.0
    assert m["growth_MB_per_min"] == pytest.approx(0.0, abs=1e-9) and m["flat"] is True
    assert memory_figures(steady, 6.0)["samples_after_exit"] == 0


def test_memory_sample_splits_each_process_rss_into_its_kinds() -> None:
    from exoapp.bench import _comm, _rss_status, memory_sample

    child = subprocess.Popen(
        [sys.executable, "-c", "import sys; print('up', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdin is not None and child.stdout is not None
    try:
        assert child.stdout.readline() == "up\n"
        name = _comm(child.pid)
        total, parts = memory_sample(os.getpid())
        assert {"control anon", "control file", "control shmem", f"{name} anon", f"{name} file"} <= set(parts)
        # VmRSS is the sum of the three kinds, process by process, read apart: allow a few pages.
        assert abs(sum(parts.values()) - total) < 64 * 4096
        assert parts[f"{name} anon"] > 0 and parts["control anon"] > parts[f"{name} anon"]
    finally:
        child.stdin.close()
        child.wait()
    assert _rss_status(child.pid) == {}
