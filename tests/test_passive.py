"""The passive following mode in simulation: the task, profiles resumed across sessions (docs/passive.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from exoapp.errors import DataError, ExoappError
from exoapp.promp.individualize import Individualizer
from exoapp.promp.profile import PatientProfile

LIFT_S = 0.75  # a short task so that a test session is a few seconds
CYCLE_S = 2 * LIFT_S
SHORT = {
    "lift_s": LIFT_S,
    "lower_s": LIFT_S,
    "n_explore": 3,
    "restarts": 1,
    "max_iterations": 6,
    "eval_repetitions": 1,
    "grid": 40,
    "tol_deg": 0.0,  # run each restart to max_iterations: the test knows where it stands
}


@pytest.fixture(scope="module", autouse=True)
def _needs_data() -> None:
    from exoapp.data.ueadl import dataset_root

    try:
        dataset_root()
    except DataError as e:
        pytest.skip(f"UE-ADL dataset absent: {e}")


def _session(tmp: Path, cycles: int, options: dict[str, Any], **passive: Any) -> dict[str, Any]:
    from exoapp.runtime.session import RunOptions, run_session

    p = run_session(
        RunOptions(
            mode="passive",
            scenario="severe-raise",  # type: ignore[arg-type]
            duration_s=(cycles + 2)
            * CYCLE_S,  # + the warm-up; the last cycle is cut by the end-of-session stop
            seed=0,
            sessions_dir=tmp / "sessions",
            mode_options=options,
            overrides={
                "passive": {**SHORT, **passive, "profiles_dir": str(tmp / "patients")},
                "recorder": {"rerun": False},
            },
        )
    )
    summ = json.loads((p / "summary.json").read_text())
    assert summ["stopped_by"] is None or "end of session" in str(summ["stopped_by"]), summ["stopped_by"]
    return summ["mode_summary"]["passive"]


def test_the_task_lifts_and_lowers_and_counts_only_whole_lifts(tmp_path: Path) -> None:
    s = _session(tmp_path, 3, {"score": "proxy", "refine": False})
    kinds = [c["kind"] for c in s["cycles"]]
    assert kinds == ["baseline", "learn", "learn"]  # the warm-up cycle is not measured
    assert [c.get("k") for c in s["cycles"][1:]] == [1, 2]
    assert s["score_scale"] is not None and s["score_scale"] > 0
    for c in s["cycles"]:
        assert c["rmse_deg"] > 0 and np.isfinite(c["cost"])
    assert s["refine"] is False and s["score_source"] == "proxy"


def test_a_resumed_profile_continues_from_the_saved_distribution(tmp_path: Path) -> None:
    opts = {"patient": "P001", "score": "proxy", "refine": True}
    s1 = _session(tmp_path, 5, opts)  # baseline + 3 exploration + 1 improvement
    assert s1["resumed_from"] is None
    prof = PatientProfile.load(tmp_path / "patients", "P001")
    assert prof.state is not None and len(prof.sessions) == 1
    saved = Individualizer.from_dict(prof.state)
    assert (saved.phase, saved.k) == ("improve", 4)
    assert saved.k == s1["individualization"]["k"]

    s2 = _session(tmp_path, 4, opts)
    # The second session starts from the saved distribution, at the saved iteration.
    assert s2["resumed_from"] == {"phase": "improve", "k": 4}
    assert s2["start_mu_norm"] == pytest.approx(float(np.linalg.norm(saved.current().mu)), rel=1e-12)
    learn = [c for c in s2["cycles"] if c["kind"] == "learn"]
    assert learn[0]["k"] == 5
    assert "baseline" not in [c["kind"] for c in s2["cycles"]]  # the original assistance ran once
    assert s2["score_scale"] == pytest.approx(s1["score_scale"])
    prof2 = PatientProfile.load(tmp_path / "patients", "P001")
    assert len(prof2.sessions) == 2
    after = Individualizer.from_dict(prof2.state or {})
    assert after.k >= 6 and after.phase == "done"  # max_iterations 6 reached in session 2
    assert s2["individualized"] is not None  # the individualized assistance was measured


def test_bad_options_fail_before_anything_is_written(tmp_path: Path) -> None:
    from exoapp.runtime.session import RunOptions, run_session

    for opts, msg in (
        ({"patient": "../x"}, "not valid"),
        ({"score": "magic"}, "score"),
        ({"refine": "yes"}, "refine"),
        ({"bogus": 1}, "unknown option"),
    ):
        with pytest.raises(ExoappError, match=msg):
            run_session(RunOptions(mode="passive", duration_s=1.0, sessions_dir=tmp_path, mode_options=opts))
    assert not any(tmp_path.iterdir())


def test_shortened_eval_refinement_individualizes_better(tmp_path: Path) -> None:
    """Figure 20's comparison on a shortened run (N_s = 8, one restart, a 1.5 s lift), seeds 0-2:
    with refinement the individualized assistance's score and cost are below the original's and
    below those without refinement on every seed, and so is its tracking RMSE over the seeds. The
    full run (docs/passive.md) is `exoapp eval passive --json`.

    The RMSE is compared over seeds, not per seed, because on a run this short one seed's
    figure moves with the QP's rounding: piqp 0.6.4 and 0.7.0 solve the same plans to within
    4e-10 degrees, yet seed 0's normalized RMSE with refinement is 0.81 with one and 1.02 with
    the other (seed 2's: 1.07 and 0.91), while the three seeds' mean is 0.90 and 0.91 and the
    arm without refinement's 0.98 with both (docs/passive.md, "How much one seed says")."""
    from exoapp.eval.passive import run

    rmse_with, rmse_without = [], []
    for seed in (0, 1, 2):
        r = run(
            seed=seed,
            restarts=1,
            n_explore=8,
            max_iterations=16,
            lift_s=1.5,
            chunk_cycles=22,
            sessions_dir=tmp_path / str(seed),
        )
        w, wo = r["with_refinement"], r["without_refinement"]
        assert w["original"] == wo["original"]  # the same base in both arms (same seed, no refinement)
        for k in ("score", "cost"):
            assert w["normalized"][k] < 1.0, (seed, k, w["normalized"])
            assert w["normalized"][k] < wo["normalized"][k], (seed, k, w["normalized"], wo["normalized"])
        assert w["iterations"] is not None and wo["iterations"] is not None
        rmse_with.append(w["normalized"]["rmse_deg"])
        rmse_without.append(wo["normalized"]["rmse_deg"])
    assert np.mean(rmse_with) < 1.0, rmse_with
    assert np.mean(rmse_with) < np.mean(rmse_without), (rmse_with, rmse_without)


def _bare_ctx(add_worker: Any, events: list[tuple[str, str]], **kw: Any) -> Any:
    from exoapp.backends.base import Sensors
    from exoapp.config import AppConfig
    from exoapp.modes.base import ModeContext

    return ModeContext(
        cfg=AppConfig(),
        dynamics=None,  # type: ignore[arg-type]
        dt_s=1e-3,
        sensors=Sensors(),
        scenario={},
        options={},
        rng=np.random.default_rng(0),
        log_event=lambda kind, msg, **extra: events.append((kind, msg)),
        add_worker=add_worker,
        controller=None,  # type: ignore[arg-type]
        friction=None,
        set_controller=lambda c: None,
        **kw,
    )


def test_request_stop_sets_the_loops_stop_event_once_from_any_thread() -> None:
    import threading

    class Loop:  # what run_session hands a mode: the loop's bound add_worker
        def __init__(self) -> None:
            self.stop_event = threading.Event()

        def add_worker(self, w: Any) -> None:
            pass

    loop = Loop()
    events: list[tuple[str, str]] = []
    ctx = _bare_ctx(loop.add_worker, events)
    assert ctx.stop_event is loop.stop_event and ctx.stop_requested is None
    threads = [threading.Thread(target=ctx.request_stop, args=(f"done {i}",)) for i in range(16)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert loop.stop_event.is_set()
    assert len(events) == 1 and events[0][0] == "mode.stop_requested"
    assert ctx.stop_requested == events[0][1]
    # A context built by hand (no loop behind add_worker) gets its own event.
    own = _bare_ctx(lambda w: None, [])
    own.request_stop("x")
    assert own.stop_event is not None and own.stop_event.is_set()


def test_the_mode_ends_the_session_once_the_individualized_assistance_is_measured(tmp_path: Path) -> None:
    """stop_when_done: a normal end (status complete, an event) at the end of the cycle after the
    last measured lift, long before the planned duration; the profile is saved."""
    from exoapp.runtime.session import RunOptions, run_session
    from exoapp.sessions.readers import signals_numpy

    cycles = 1 + 1 + 6 + 1  # warm-up, baseline, 3 exploration + 3 improvement, final
    p = run_session(
        RunOptions(
            mode="passive",
            scenario="severe-raise",  # type: ignore[arg-type]
            duration_s=(cycles + 6) * CYCLE_S,
            seed=0,
            sessions_dir=tmp_path / "sessions",
            mode_options={"patient": "P002", "score": "proxy", "refine": True, "stop_when_done": True},
            overrides={
                "passive": {**SHORT, "profiles_dir": str(tmp_path / "patients")},
                "recorder": {"rerun": False},
            },
        )
    )
    summ = json.loads((p / "summary.json").read_text())
    ps = summ["mode_summary"]["passive"]
    assert summ["status"] == "complete", summ.get("status")
    assert summ["stopped_by"] == "stop requested"
    assert ps["stop_requested"] and ps["individualized"] is not None
    assert ps["individualization"]["phase"] == "done"
    kinds = [json.loads(line)["kind"] for line in (p / "events.jsonl").read_text().splitlines()]
    assert kinds.count("mode.stop_requested") == 1
    t = signals_numpy(p)["t"]
    # Stopped at the end of the cycle that measured the assistance (+ the safe stop), not at the
    # planned end 6 cycles later.
    assert cycles * CYCLE_S <= float(t[-1]) < (cycles + 1) * CYCLE_S + 1.0, float(t[-1])
    prof = PatientProfile.load(tmp_path / "patients", "P002")
    assert Individualizer.from_dict(prof.state or {}).phase == "done"


def test_each_cost_is_attached_to_the_reference_that_was_played(tmp_path: Path) -> None:
    """fit=reference: with refinement on, the weight vectors entering (36)-(37) are those of the
    sampled references q_r (recorded every tick), not the refined plans q_d."""
    from exoapp.promp.model import ProMP
    from exoapp.sessions.readers import signals_numpy

    s = _session(tmp_path, 4, {"patient": "P003", "score": "proxy", "refine": True, "fit": "reference"})
    assert s["fit"] == "reference"
    p = Path(s["profile"]).parent.parent / "sessions"
    sig = signals_numpy(next(p.iterdir()))
    ind = Individualizer.from_dict(PatientProfile.load(tmp_path / "patients", "P003").state or {})
    n_lift = round(LIFT_S / 1e-3)
    learn = [c for c in s["cycles"] if c["kind"] == "learn"]
    assert len(learn) == len(ind.explore_omegas) == 3
    pm = ProMP(ind.prior.n_basis, 3, LIFT_S, ind.prior.mu, ind.prior.cov, ind.prior.width)
    gaps_r, gaps_d = [], []
    for c, om in zip(learn, ind.explore_omegas, strict=True):
        k0 = c["cycle"] * round(CYCLE_S / 1e-3)
        q = pm.trajectory(om, n_lift + 1)[0]
        rows = slice(k0, k0 + n_lift + 1)
        q_r = np.stack([sig[f"q_r_{j}"][rows] for j in (1, 2, 4)], 1)
        q_d = np.stack([sig[f"q_d_{j}"][rows] for j in (1, 2, 4)], 1)
        gaps_r.append(float(np.max(np.abs(q - q_r))))
        gaps_d.append(float(np.max(np.abs(q - q_d))))
    assert max(gaps_r) < 1e-9, gaps_r
    assert min(gaps_d) > 1e-4, gaps_d  # the refined plan differs: the test can tell them apart


def test_profiles_live_in_the_sessions_root_the_mode_is_told(tmp_path: Path) -> None:
    """With the config's default profiles_dir, the mode keeps profiles in <sessions root>/patients
    (the sessions root Mode.prepare is given), not in sessions/ of the working folder."""
    from exoapp_modes.passive import PassiveMode

    from exoapp.backends.base import Sensors
    from exoapp.config import load_config
    from exoapp.promp.profile import list_profiles

    cfg = load_config(None, {"passive": SHORT})
    sensors = Sensors()
    sensors.q[:] = np.radians([-20.0, 0.0, 0.0, 65.0, 0.0])
    ctx = _bare_ctx(lambda w: None, [])
    ctx.cfg, ctx.sensors = cfg, sensors
    ctx.options = {"patient": "P004", "refine": False}
    mode = PassiveMode()
    mode.prepare(cfg, ctx.options, tmp_path / "elsewhere")
    mode.enter(ctx)
    out = mode.exit()["passive"]
    assert Path(out["profile"]) == tmp_path / "elsewhere" / "patients" / "P004.json"
    assert [r["patient"] for r in list_profiles(tmp_path / "elsewhere" / "patients")] == ["P004"]


def test_a_run_keeps_profiles_in_its_sessions_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`exoapp run --sessions DIR --patient X` keeps X's profile in DIR/patients, wherever the
    working folder is (the config's default profiles_dir)."""
    from exoapp.runtime.session import RunOptions, run_session

    monkeypatch.chdir(tmp_path)
    root = tmp_path / "elsewhere"
    run_session(
        RunOptions(
            mode="passive",
            scenario="severe-raise",  # type: ignore[arg-type]
            duration_s=3 * CYCLE_S,
            sessions_dir=root,
            mode_options={"patient": "P005", "score": "proxy", "refine": False},
            overrides={"passive": SHORT, "recorder": {"rerun": False}},
        )
    )
    assert (root / "patients" / "P005.json").is_file()
    assert not (tmp_path / "sessions").exists()
    # `exoapp patients --sessions DIR` lists what that run saved.
    from typer.testing import CliRunner

    from exoapp.cli import app

    res = CliRunner().invoke(app, ["patients", "--sessions", str(root), "--json"])
    assert res.exit_code == 0, res.output
    assert [r["patient"] for r in json.loads(res.output)] == ["P005"]
