"""Can the refinement's s-term lower the diffusion detector's score in passive following?

docs/passive.md ("Why refinement does not converge faster here") asks which part makes the
refinement provoke anomaly episodes with the diffusion detector: the detector's gradient or the
QP's use of it. ``exoapp eval score-lever`` measures the three links, on the ``passive`` mode with
the severely impaired patient of ``severe-raise`` and the live diffusion detector (``score=auto``):

1. **sweep**: one session per ``refinement.s_weight`` (w_s of eq. 11), the same seed, so every
   session plays the same references: the original assistance's lifts (no refinement) and the
   first ``n_lifts`` exploration lifts (refined). Per lift: its mean score, cost (33) and how far
   the plan q_d left the reference q_r. If the s-term works, a larger w_s gives lower scores.
2. **lever**: on the w_s = 1 session's recorded detector windows (block means, as the live
   detector sees them), every second: s, ‖∂s/∂τ_e‖, and the score after moving the newest
   ``GRAD_SAMPLES`` samples' τ_e by ε N·m along −∂s/∂τ_e, against the linear prediction
   s − ε‖∂s/∂τ_e‖ the s-state makes.
3. **response**: how the measured interaction torque answers the plan's deviation from the
   reference (q_d − q_r), a least-squares FIR fit over 150 ms on joints 2 and 4 after a 2 Hz
   high-pass (the lift itself is slow), against the s-state's model of eq. (11), which holds the
   patient still: δτ_e = −K_a δq_d for as long as the deviation lasts, K_a = w(s)K_d.
"""

from __future__ import annotations

import multiprocessing as mp
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exoapp.eval.passive import ANOMALOUS_S, SCENARIO

S_WEIGHTS = (1.0, 0.1, 0.01, 0.0)
EPS_NM = (0.2, 0.5, 1.0)  # τ_e steps of the lever check, N·m
FIR_S = 0.15  # length of the response fit
FIR_STEP = 5  # ticks between the fit's taps
HIGHPASS_HZ = 2.0
RESPONSE_JOINTS = (1, 3)  # joints 2 and 4 (0-based): the lift's shoulder and elbow


def _session(args: tuple[float, int, int, str]) -> str:
    """One passive session with the live diffusion detector at s_weight (in a child process)."""
    s_weight, seed, n_lifts, root = args
    from exoapp.config import AppConfig
    from exoapp.runtime.session import RunOptions, run_session

    pc = AppConfig().passive
    cycles = 1 + pc.eval_repetitions + n_lifts  # the warm-up, the original assistance, the lifts
    opts = RunOptions(
        mode="passive",
        scenario=SCENARIO,  # type: ignore[arg-type]
        duration_s=cycles * (pc.lift_s + pc.lower_s) + 1.0,
        seed=seed,
        sessions_dir=Path(root) / f"w{s_weight:g}",
        mode_options={"refine": True, "score": "auto"},
        overrides={
            "detector": {"enabled": True, "model": "diffusion"},
            "refinement": {"s_weight": s_weight},
            "recorder": {"rerun": False},
        },
    )
    return str(run_session(opts))


def lifts(session: Path) -> list[dict[str, Any]]:
    """The session's measured lifts in order (its ``passive.repetition`` events)."""
    from exoapp.sessions.readers import read_events

    keep = ("cycle_kind", "refine", "score", "cost", "rmse_deg", "plan_max_deg")
    return [{k: e.get(k) for k in keep} for e in read_events(session) if e["kind"] == "passive.repetition"]


def lever(
    samples: NDArray[np.float64], scorer: Any, *, every: int = 200, eps: Sequence[float] = EPS_NM
) -> dict[str, Any]:
    """The gradient's use as a lever (module docstring, 2) on windows ending every ``every``
    samples of ``samples`` (M × 21 detector samples)."""
    from exoapp.detect.diffusion import GRAD_SAMPLES
    from exoapp.detect.windows import L_S, TAU_E

    rows = []
    for end in range(L_S, len(samples) + 1, every):
        w = samples[end - L_S : end]
        s0, g = scorer.score_and_grad(w)
        n = float(np.linalg.norm(g))
        row: dict[str, Any] = {"end_sample": end, "s": s0, "grad_norm_per_Nm": n, "steps": []}
        for e in eps:
            moved = w.copy()
            if n > 0:
                moved[L_S - GRAD_SAMPLES :, TAU_E] -= e * g / n
            row["steps"].append({"eps_Nm": e, "predicted": s0 - e * n, "actual": float(scorer.score(moved))})
        rows.append(row)

    def summary(sel: list[dict[str, Any]]) -> dict[str, Any] | None:
        if not sel:
            return None
        gn = np.array([r["grad_norm_per_Nm"] for r in sel])
        out: dict[str, Any] = {
            "windows": len(sel),
            "score_median": float(np.median([r["s"] for r in sel])),
            "grad_norm_median": float(np.median(gn)),
            "grad_norm_max": float(gn.max()),
        }
        for k, e in enumerate(eps):
            act = np.array([r["steps"][k]["actual"] for r in sel])
            pred = np.array([r["steps"][k]["predicted"] for r in sel])
            s0 = np.array([r["s"] for r in sel])
            out[f"eps_{e:g}"] = {
                "predicted_change_median": float(np.median(pred - s0)),
                "actual_change_median": float(np.median(act - s0)),
                "lowered_fraction": float(np.mean(act < s0)),
            }
        return out

    return {
        "normal": summary([r for r in rows if r["s"] <= ANOMALOUS_S]),
        "anomalous": summary([r for r in rows if r["s"] > ANOMALOUS_S]),
        "windows": rows,
    }


def response(
    q_d: NDArray[np.float64],
    q_r: NDArray[np.float64],
    tau_e: NDArray[np.float64],
    q: NDArray[np.float64],
    rate_hz: float,
    joints: Sequence[int] = RESPONSE_JOINTS,
) -> dict[str, Any]:
    """τ_e's (and q's) response to the plan's deviation q_d − q_r (module docstring, 3): FIR taps
    every ``FIR_STEP`` ticks over ``FIR_S``; per joint the first tap, the sum (the response to a
    held deviation) and the fit's R²."""
    from scipy.signal import butter, sosfiltfilt

    sos = butter(2, HIGHPASS_HZ, "highpass", fs=rate_hz, output="sos")
    lags = range(0, round(FIR_S * rate_hz), FIR_STEP)
    skip = max(lags) + 1
    out: dict[str, Any] = {}
    for j in joints:
        x = sosfiltfilt(sos, q_d[:, j] - q_r[:, j])
        X = np.stack([np.roll(x, k) for k in lags], 1)[skip:]
        fit = {}
        for name, y in (("tau_e", tau_e[:, j]), ("q", q[:, j])):
            Y = sosfiltfilt(sos, y)[skip:]
            h, *_ = np.linalg.lstsq(X, Y, rcond=None)
            r2 = 1.0 - float(np.var(Y - X @ h) / np.var(Y)) if np.var(Y) > 0 else float("nan")
            fit[name] = {"first_tap": float(h[0]), "sum": float(h.sum()), "r2": r2}
        out[f"joint_{j + 1}"] = {
            "tau_e_first_tap_Nm_per_rad": fit["tau_e"]["first_tap"],
            "tau_e_held_Nm_per_rad": fit["tau_e"]["sum"],
            "tau_e_r2": fit["tau_e"]["r2"],
            "q_held_per_rad": fit["q"]["sum"],
            "deviation_max_deg": float(np.degrees(np.abs(q_d[:, j] - q_r[:, j]).max())),
        }
    return out


def run(
    *,
    seed: int = 0,
    n_lifts: int = 14,
    s_weights: Sequence[float] = S_WEIGHTS,
    sessions_dir: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The three measurements (module docstring); the sessions run two at a time."""
    from exoapp.config import AppConfig
    from exoapp.control.impedance import weighting
    from exoapp.detect.live import load_scorer
    from exoapp.detect.windows import session_samples, ticks_per_sample
    from exoapp.errors import ExoappError
    from exoapp.sessions.readers import signals_numpy

    if not s_weights or max(s_weights) <= 0.0 or min(s_weights) < 0.0:
        raise ExoappError("eval score-lever: s_weight must be >= 0, and at least one positive")
    cfg = AppConfig()
    tmp = None
    if sessions_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="exoapp-eval-lever-")
        sessions_dir = Path(tmp.name)
    sessions_dir.mkdir(parents=True, exist_ok=True)
    try:
        if progress:
            progress(f"{len(s_weights)} passive sessions with the diffusion detector, two at a time")
        jobs = [(float(w), seed, n_lifts, str(sessions_dir)) for w in s_weights]
        with mp.get_context("spawn").Pool(min(2, len(jobs))) as pool:
            paths = pool.map(_session, jobs)  # a session's ExoappError is raised here
        sweep = []
        for w, p in zip(s_weights, paths, strict=True):
            ls = lifts(Path(p))
            learn = [x for x in ls if x["cycle_kind"] == "learn"]
            base = [x for x in ls if x["cycle_kind"] == "baseline"]
            sweep.append(
                {
                    "s_weight": float(w),
                    "session": p,
                    "original_scores": [x["score"] for x in base],
                    "lift_scores": [x["score"] for x in learn],
                    "lift_costs": [x["cost"] for x in learn],
                    "lift_plan_max_deg": [x["plan_max_deg"] for x in learn],
                    "mean_lift_score": float(np.mean([x["score"] for x in learn])) if learn else None,
                    "anomalous_lifts": sum(x["score"] > ANOMALOUS_S for x in learn),
                }
            )
        strongest = max(range(len(s_weights)), key=lambda i: s_weights[i])
        strong = Path(paths[strongest])
        if progress:
            progress(f"the gradient as a lever, on the w_s = {s_weights[strongest]:g} session")
        scorer = load_scorer("diffusion", None, ddim_steps=0, fixed_noise=True, threads=2)
        k = ticks_per_sample(cfg.loop.rate_hz, scorer.sample_rate_hz)
        lev = lever(session_samples(strong, k), scorer, every=round(scorer.sample_rate_hz))
        cols = [f"{n}_{i}" for n in ("q_d", "q_r", "tau_e", "q") for i in range(1, 6)]
        d = signals_numpy(strong, cols)

        def m(n: str) -> NDArray[np.float64]:
            return np.stack([np.asarray(d[f"{n}_{i}"], dtype=np.float64) for i in range(1, 6)], 1)

        resp = response(m("q_d"), m("q_r"), m("tau_e"), m("q"), cfg.loop.rate_hz)
        K_d = np.asarray(cfg.controller.K_d, dtype=float)
        model = {
            f"joint_{j + 1}": {
                "at_low_score": -weighting(0.0, cfg.controller) * float(K_d[j]),
                "at_high_score": -weighting(10.0, cfg.controller) * float(K_d[j]),
            }
            for j in RESPONSE_JOINTS
        }
        return {
            "seed": seed,
            "scenario": SCENARIO,
            "n_lifts": n_lifts,
            "sweep": sweep,
            "lever": {k_: v for k_, v in lev.items() if k_ != "windows"},
            "lever_session": str(strong),
            "response": resp,
            "model_tau_e_per_rad": model,
        }
    finally:
        if tmp is not None:
            tmp.cleanup()
