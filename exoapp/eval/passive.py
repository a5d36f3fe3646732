"""The paper's passive following experiment (Results, "Passive Following Training", Figs. 19-20).

Two sessions of the ``passive`` mode on the raise-arm task with the simulated severely impaired
patient of ``severe-raise`` (no intention, arm weight unsupported, spastic resistance), the same
seed, one with the online refinement (eq. 11) and one without (q_d = q_r, q̇_d, q̈_d from the
ProMP, the ablation of Figure 19a-c). Each session runs the whole individualization of
Algorithm 3 for a new patient (exploration N_s, improvement, restarts), so nothing carries over
between the two. Per session the figures are

* the iterations to converge: repetitions of the kept restart, exploration included (the paper's
  count: 55 with refinement, 67 without), those of every restart, and the total the whole
  individualization took (the exploration once, then every restart's improvement);
* the final spread: the mean std of the kept distribution's trajectory over the lift and the task
  joints, conditioned on the start pose (deg, Figure 19's band);
* tracking RMSE, mean anomaly score and cost (33), each averaged over the lifts of the
  individualized assistance (the kept distribution's mean) and normalized to the original
  assistance (the demonstrations' mean, played without refinement, measured at the start of the
  same session), as in Figure 20.

The anomaly score is the mode's ``score`` option: ``proxy`` by default (the stand-in of
docs/passive.md, which needs no model); ``auto`` uses the live detector when ``detector.enabled``
is set in the config and its weights load (the diffusion detector's, weights/detector.safetensors,
or the VAE baseline's). The two sessions run in two processes at once.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from exoapp.config import AppConfig
from exoapp.versions import package_versions

SCENARIO = "severe-raise"
PAPER = {"iterations_with_refinement": 55, "iterations_without_refinement": 67}
STOP_MARGIN_S = 2.0  # the safe stop at the end of a session, and a little more
# A lift is counted anomalous when its mean score exceeds this: with the detector, w(s) of eq. (40)
# is at its floor from s ≈ 0.45 (docs/detector.md); the proxy has its own scale (baseline ≈ 0.5).
ANOMALOUS_S = 0.45


def planned_cycles(pc: Any) -> int:
    """Cycles a session needs in the worst case: the original assistance, every restart at its
    largest number of iterations (sharing the exploration), the individualized assistance."""
    n_s, m = pc.n_explore, max(pc.max_iterations, pc.n_explore + 1)
    return pc.eval_repetitions + m + (pc.restarts - 1) * (m - n_s) + pc.eval_repetitions


def _arm(
    refine: bool,
    seed: int,
    root: str,
    overrides: dict[str, Any],
    score: str,
    chunk_cycles: int,
    max_sessions: int,
    progress: Any,
    config: str | None = None,
    fit: str = "desired",
) -> None:
    """One arm in a child process: a new patient's profile carried through sessions of
    ``chunk_cycles`` repetitions until the individualized assistance has been measured (the
    paper's daily-session pattern); the mode ends the last session itself once that assistance
    has been measured (``stop_when_done``). Writes <root>/arm-<refine>.json with the session
    folders."""
    from exoapp.runtime.session import RunOptions, run_session

    out = Path(root) / f"arm-{int(refine)}.json"
    arm_dir = Path(root) / f"arm-{int(refine)}"
    pc = overrides["passive"]
    cycle_s = pc["lift_s"] + pc["lower_s"]
    over = {**overrides, "passive": {**pc, "profiles_dir": str(arm_dir / "patients")}}
    done_s = 0.0
    sessions: list[str] = []
    try:
        for _ in range(max_sessions):
            duration_s = (chunk_cycles + 1) * cycle_s + STOP_MARGIN_S  # + the warm-up repetition

            def prog(t: float, total: float, base: float = done_s) -> None:
                progress.value = base + t

            p = run_session(
                RunOptions(
                    mode="passive",
                    scenario=SCENARIO,  # type: ignore[arg-type]
                    duration_s=duration_s,
                    seed=seed + len(sessions),
                    sessions_dir=arm_dir / "sessions",
                    mode_options={
                        "refine": refine,
                        "score": score,
                        "patient": "EVAL",
                        "fit": fit,
                        "stop_when_done": True,
                    },
                    overrides=over,
                    config=Path(config) if config else None,
                ),
                progress=prog,
            )
            done_s += duration_s
            sessions.append(str(p))
            summ = json.loads((p / "summary.json").read_text())
            ps = summ["mode_summary"]["passive"]
            by = summ.get("stopped_by")
            if by and "end of session" not in str(by) and not ps.get("stop_requested"):
                raise RuntimeError(f"session {p} stopped early: {by}")
            if ps.get("stop_requested"):  # every lift of the individualized assistance measured
                break
        out.write_text(json.dumps({"sessions": sessions}))
    except BaseException as e:  # reported by the parent
        out.write_text(json.dumps({"error": f"{type(e).__name__}: {e}", "sessions": sessions}))
        raise


def figures(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """The experiment's figures from an arm's ``mode_summary.passive`` of every session, in order:
    the original assistance is measured in the first session, the individualized one in the last,
    Algorithm 3's repetitions in all of them."""
    first, last = summaries[0], summaries[-1]
    ind = last["individualization"]
    base, final = first.get("original"), last.get("individualized")
    norm = None
    if base and final:
        norm = {k: (final[k] / base[k] if base[k] > 0 else None) for k in ("rmse_deg", "score", "cost")}
    its = [r["iterations"] for r in ind.get("restarts", [])]
    n_s = int(ind.get("explored", 0))
    return {
        "iterations": ind.get("iterations"),
        # Every repetition of Algorithm 3 the individualization took: the shared exploration once,
        # then each restart's improvement (another reading of the paper's "the experiment spanned
        # 55 / 67 iterations").
        "total_iterations": n_s + sum(i - n_s for i in its) if its else None,
        "restart_iterations": its,
        "restart_converged": [r["converged"] for r in ind.get("restarts", [])],
        "restart_spread_deg": [r["spread_deg"] for r in ind.get("restarts", [])],
        "kept_restart": ind.get("best"),
        "spread_deg": ind.get("spread_deg"),
        "original": base,
        "individualized": final,
        "normalized": norm,
        "score_scale": last.get("score_scale"),
        "sessions": len(summaries),
        "lifts": _lifts([c for s in summaries for c in s.get("cycles", []) if c.get("kind") == "learn"]),
    }


def _lifts(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """What Algorithm 3's lifts looked like: how many, how many were anomalous by the score's own
    scale (mean s above ANOMALOUS_S), how far the plan left the sampled reference (refinement)."""
    if not rows:
        return {"n": 0}
    score = np.array([r["score"] for r in rows])
    cost = np.array([r["cost"] for r in rows])
    plan = np.array([r.get("plan_rmse_deg", math.nan) for r in rows])
    return {
        "n": len(rows),
        "anomalous": int(np.sum(score > ANOMALOUS_S)),
        "cost_median": float(np.median(cost)),
        "cost_max": float(np.max(cost)),
        "plan_rmse_deg_median": float(np.median(plan)),
        "plan_max_deg": float(max(r.get("plan_max_deg", math.nan) for r in rows)),
    }


def run(
    *,
    seed: int = 0,
    restarts: int | None = None,
    max_iterations: int | None = None,
    n_explore: int | None = None,
    lift_s: float | None = None,
    score: str = "proxy",
    fit: str = "desired",
    chunk_cycles: int = 20,
    config: Path | None = None,
    sessions_dir: Path | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> dict[str, Any]:
    """Both arms (module docstring); ``progress(done_s, total_s)`` in simulated seconds. ``config``:
    a config TOML for every session (e.g. ``[detector] enabled = true`` with ``score="auto"``);
    ``fit``: the mode's option of that name (what each cost is attached to, docs/passive.md)."""
    from exoapp.config import load_config

    cfg = load_config(config, {}) if config else AppConfig()
    pc_over: dict[str, Any] = {}
    for k, v in (("restarts", restarts), ("max_iterations", max_iterations), ("n_explore", n_explore)):
        if v is not None:
            pc_over[k] = v
    if lift_s is not None:
        pc_over["lift_s"] = lift_s
        pc_over["lower_s"] = lift_s
    from dataclasses import replace

    pc = replace(cfg.passive, **pc_over)
    pc_over.update(lift_s=pc.lift_s, lower_s=pc.lower_s)
    overrides: dict[str, Any] = {"passive": pc_over, "recorder": {"rerun": False}}
    total_s = planned_cycles(pc) * (pc.lift_s + pc.lower_s)
    max_sessions = planned_cycles(pc) // chunk_cycles + 2
    tmp = None
    if sessions_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="exoapp-eval-passive-")
        sessions_dir = Path(tmp.name)
    sessions_dir.mkdir(parents=True, exist_ok=True)
    ctx = mp.get_context("spawn")
    try:
        values = {r: ctx.Value("d", 0.0) for r in (True, False)}
        procs = {
            r: ctx.Process(
                target=_arm,
                args=(
                    r,
                    seed,
                    str(sessions_dir),
                    overrides,
                    score,
                    chunk_cycles,
                    max_sessions,
                    values[r],
                    str(config) if config else None,
                    fit,
                ),
                name=f"exoapp-eval-passive-{int(r)}",
            )
            for r in (True, False)
        }
        for p in procs.values():
            p.start()
        try:
            while any(p.is_alive() for p in procs.values()):
                time.sleep(0.5)
                if progress is not None:
                    progress(sum(v.value for v in values.values()), 2 * total_s)
        finally:
            for p in procs.values():
                if p.is_alive():
                    p.terminate()
                p.join()
        arms: dict[str, Any] = {}
        for r, label in ((True, "with_refinement"), (False, "without_refinement")):
            f = sessions_dir / f"arm-{int(r)}.json"
            res = json.loads(f.read_text()) if f.is_file() else {"error": "the session process died"}
            if "error" in res:
                from exoapp.errors import ExoappError

                raise ExoappError(f"eval passive: the session {label} failed: {res['error']}")
            ss = res["sessions"]

            def mode_summary(p: str) -> dict[str, Any]:
                return json.loads((Path(p) / "summary.json").read_text())["mode_summary"]["passive"]

            arms[label] = {
                **figures([mode_summary(p) for p in ss]),
                "session_folders": ss,
            }
        w, wo = arms["with_refinement"], arms["without_refinement"]
        nw, nwo = w["normalized"] or {}, wo["normalized"] or {}
        keys = ("rmse_deg", "score", "cost")

        def lt(a: Any, b: Any) -> bool:
            return a is not None and b is not None and math.isfinite(a) and math.isfinite(b) and a < b

        checks = {
            "fewer_iterations_with_refinement": lt(w["iterations"], wo["iterations"]),
            "narrower_with_refinement": lt(w["spread_deg"], wo["spread_deg"]),
            "individualized_below_original": all(lt(nw.get(k), 1.0) for k in keys),
            "higher_without_refinement": all(lt(nw.get(k), nwo.get(k)) for k in keys),
        }
        return {
            "seed": seed,
            "scenario": SCENARIO,
            "score": score,
            "fit": fit,
            "config": str(config) if config else None,
            "versions": package_versions(),  # these figures move with piqp's rounding (exoapp/versions.py)
            "passive": {
                k: getattr(pc, k)
                for k in (
                    "n_explore",
                    "restarts",
                    "max_iterations",
                    "tol_deg",
                    "temperature",
                    "lift_s",
                    "lower_s",
                )
            },
            "paper": PAPER,
            **arms,
            "checks": checks,
            "kept_sessions": tmp is None,
        }
    finally:
        if tmp is not None:
            tmp.cleanup()
