"""``exoapp eval detector``: the detectors live in simulated anomalies; ROC AUC, recovery, Figure 15.

For each scenario and each model (``diffusion``, ``vae``) one session runs with that detector live
(``detector.enabled``). By default (``mode="paper"``) each scenario runs in the condition of the
paper's own experiment (:data:`PAPER_MODES`): in ``track`` mode, where the robot guides the person
along the scenario's own sinusoid (:func:`track_options`) and the person trembles or deviates from
it, and, for the excessive movement, in ``transparent`` mode, where the person lowers the arm past
the normal range and the robot yields. ``mode="track"`` or ``"transparent"`` runs every scenario in
that one mode (docs/detector.md has both tables). In track mode w(s) acts, so each model's session
is its own closed loop. From the session's own ``signals.parquet``:

* **ROC AUC** of the per-tick ``anomaly_score`` against ``label_anomaly`` (rank-based, ties averaged:
  ``scipy.stats.rankdata``), over the *evaluated ticks*: from the first score (the window is full,
  t ≥ 0.5 s at 200 Hz) to the start of the closing safe stop (the first tick with ``safety_state`` ≥ 2). To
  recompute it: ``s, y = anomaly_score, label_anomaly`` on ``t >= first nonzero score`` and before the
  first ``safety_state >= 2``; AUC = (Σ ranks of s over y − n₁(n₁+1)/2) / (n₁ n₀).
* **Recovery** after each event: the *normal level* is the 99th percentile of the score over the
  evaluated ticks at least ``FAR_S`` = 2 s from any event; the recovery time is the last moment in
  [end, end + ``HORIZON_S``] (cut at the next event and at the stop) with the score above that level,
  minus the event's end (0 when the score is already normal at the end).
* **Figure 15** (``impedance``): the conflict scenario in ``track`` mode (the robot guides the
  person along the scenario's own sinusoid) twice, with the diffusion detector driving w(s) and with
  constant impedance (no detector: s = 0, w = 2); reported: w during the events, and the RMS of the
  interaction torque ‖τ_e‖ during the events for both runs.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

# ``mode="paper"``: each scenario in the condition of the paper's own experiment ("Anomaly
# Detection"): the tremor with the robot held at rest, the balance deviation with the robot holding
# "a static equilibrium position ... in which the robot offered assistance" (the robot guides:
# track), and the excessive movement with the participant lowering the arm "progressively across
# the motion boundary" while wearing the robot, which therefore yields (transparent).
PAPER_MODES = {"tremor": "track", "deviation": "track", "excessive": "transparent"}
FAR_S = 2.0
HORIZON_S = 3.0
MODELS = ("diffusion", "vae")
CONFLICT_SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "conflict.toml"


def roc_auc(score: NDArray[np.float64], label: NDArray[np.bool_]) -> float:
    """Area under the ROC curve (Mann-Whitney U / n₁n₀, ties averaged); NaN without both classes."""
    from scipy.stats import rankdata

    y = np.asarray(label, dtype=bool)
    n1 = int(y.sum())
    n0 = len(y) - n1
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(np.asarray(score, dtype=np.float64))
    return float((r[y].sum() - n1 * (n1 + 1) / 2.0) / (n1 * n0))


def evaluated_range(d: dict[str, NDArray[Any]]) -> NDArray[np.bool_]:
    """The ticks an AUC is computed over (see the module docstring)."""
    s = d["anomaly_score"]
    n = len(s)
    nz = np.flatnonzero(s != 0.0)
    first = int(nz[0]) if len(nz) else n
    stop = np.flatnonzero(d["safety_state"] >= 2)
    last = int(stop[0]) if len(stop) else n
    m = np.zeros(n, dtype=bool)
    m[first:last] = True
    return m


def session_metrics(session: Path, events: list[dict[str, Any]]) -> dict[str, Any]:
    """AUC, the normal level and per-event recovery of one session's recorded scores."""
    from exoapp.sessions.readers import read_summary, signals_numpy

    d = signals_numpy(session, ["t", "anomaly_score", "w", "label_anomaly", "safety_state"])
    t = np.asarray(d["t"], dtype=np.float64)
    s = np.asarray(d["anomaly_score"], dtype=np.float64)
    y = np.asarray(d["label_anomaly"], dtype=bool)
    m = evaluated_range(d)
    near = np.zeros(len(t), dtype=bool)
    for e in events:
        near |= (t >= e["start_s"] - FAR_S) & (t < e["end_s"] + FAR_S)
    base = m & ~near & ~y
    level = float(np.percentile(s[base], 99)) if base.any() else float("nan")
    t_end_eval = float(t[m][-1]) if m.any() else 0.0
    starts = sorted(e["start_s"] for e in events)
    per_event = []
    for e in events:
        end = e["end_s"]
        nxt = min([x for x in starts if x > end - 1e-9] + [end + HORIZON_S, t_end_eval])
        win = m & (t >= end) & (t < nxt)
        inside = m & (t >= e["start_s"]) & (t < end)
        above = win & (s > level)
        rec = float(t[above][-1] - end) if above.any() else 0.0
        per_event.append(
            {
                "kind": e["kind"],
                "start_s": e["start_s"],
                "end_s": end,
                "peak_score": float(s[inside].max()) if inside.any() else float("nan"),
                "recovery_s": rec,
                "horizon_s": float(nxt - end),
            }
        )
    summary = read_summary(session)
    return {
        "session": str(session),
        "auc": roc_auc(s[m], y[m]),
        "ticks": int(m.sum()),
        "anomalous_ticks": int((m & y).sum()),
        "normal_level": level,
        "score_normal_p50": float(np.percentile(s[m & ~y], 50)) if (m & ~y).any() else float("nan"),
        "score_anomaly_p50": float(np.percentile(s[m & y], 50)) if (m & y).any() else float("nan"),
        "events": per_event,
        "recovery_max_s": max((x["recovery_s"] for x in per_event), default=0.0),
        "stopped_by": summary.get("stopped_by", summary.get("extra", {}).get("stopped_by", "")),
    }


def _detector_overrides(model: str, weights: Path | None, ddim_steps: int) -> dict[str, Any]:
    d: dict[str, Any] = {"enabled": True, "model": model, "ddim_steps": ddim_steps}
    if weights is not None:
        d["weights"] = str(weights)
    return {"detector": d, "recorder": {"rerun": False}}


def _events(scenario: Any) -> list[dict[str, Any]]:
    return [{"kind": e.KIND, "start_s": e.start_s, "end_s": e.end_s} for e in scenario.events]


def paper_mode(events: list[dict[str, Any]]) -> str:
    """The mode of the paper's experiment for a scenario's events (:data:`PAPER_MODES`)."""
    modes = {PAPER_MODES.get(str(e["kind"]), "track") for e in events} or {"track"}
    if len(modes) > 1:
        from exoapp.errors import ConfigError

        kinds = sorted(str(e["kind"]) for e in events)
        raise ConfigError("events", f"mode paper: the events {kinds} need different modes")
    return modes.pop()


def track_options(scenario: Any) -> dict[str, Any]:
    """``track`` options that make the robot's reference the scenario's own sinusoid."""
    mo = scenario.motion
    if getattr(mo, "KIND", "") != "sinusoid":
        from exoapp.errors import ConfigError

        raise ConfigError("motion.kind", "the Figure 15 check needs a sinusoid motion to guide along")
    return {
        "centre_deg": list(mo.centre_deg),
        "amplitude_deg": list(mo.amplitude_deg),
        "period_s": list(mo.period_s),
        "phase_deg": list(mo.phase_deg),
        "ramp_s": float(mo.ramp_s) if mo.ramp_s > 0 else 1.0,
    }


def impedance_check(
    scenario_path: Path, *, seed: int, weights: Path | None, ddim_steps: int, sessions_dir: Path
) -> dict[str, Any]:
    """Figure 15: the conflict scenario in track mode, w(s) from the detector against constant w."""
    from exoapp.backends.sim.scenario import load_scenario
    from exoapp.runtime.session import RunOptions, run_session
    from exoapp.sessions.readers import signals_numpy

    sc = load_scenario(scenario_path)
    opts = track_options(sc)
    out: dict[str, Any] = {"scenario": str(scenario_path), "mode": "track"}
    for name, overrides in (
        ("variable", _detector_overrides("diffusion", weights, ddim_steps)),
        ("constant", {"recorder": {"rerun": False}}),
    ):
        session = run_session(
            RunOptions(
                mode="track",
                scenario=scenario_path,
                seed=seed,
                realtime=False,
                sessions_dir=sessions_dir,
                mode_options=opts,
                overrides=overrides,
            )
        )
        cols = [
            "t",
            "w",
            "anomaly_score",
            "label_anomaly",
            "safety_state",
            *(f"tau_e_{i}" for i in range(1, 6)),
        ]
        d = signals_numpy(session, cols)
        m = evaluated_range(d) if name == "variable" else np.asarray(d["safety_state"]) < 2
        y = np.asarray(d["label_anomaly"], dtype=bool)
        te = np.stack([np.asarray(d[f"tau_e_{i}"]) for i in range(1, 6)], axis=1)
        w = np.asarray(d["w"])
        ev, nor = m & y, m & ~y
        out[name] = {
            "session": str(session),
            "tau_e_rms_event_Nm": float(np.sqrt(np.mean(np.sum(te[ev] ** 2, axis=1)))),
            "tau_e_rms_normal_Nm": float(np.sqrt(np.mean(np.sum(te[nor] ** 2, axis=1)))),
            "w_event_mean": float(w[ev].mean()),
            "w_event_min": float(w[ev].min()),
            "w_normal_mean": float(w[nor].mean()),
        }
    v, c = out["variable"], out["constant"]
    out["w_drops"] = bool(v["w_event_min"] < v["w_normal_mean"] - 0.2)
    out["tau_e_reduction"] = 1.0 - v["tau_e_rms_event_Nm"] / c["tau_e_rms_event_Nm"]
    out["lower_interaction_torque"] = bool(v["tau_e_rms_event_Nm"] < c["tau_e_rms_event_Nm"])
    return out


def evaluate(
    scenarios: list[Path],
    *,
    seed: int = 0,
    models: tuple[str, ...] = MODELS,
    weights: dict[str, Path | None] | None = None,
    mode: str = "paper",
    ddim_steps: int = 0,
    sessions_dir: Path = Path("sessions/eval-detector"),
    impedance: Path | None = CONFLICT_SCENARIO,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run every scenario with each model live; return AUCs, recoveries and the Figure 15 check."""
    from exoapp.backends.sim.scenario import load_scenario
    from exoapp.runtime.session import RunOptions, run_session

    weights = weights or {}
    res: dict[str, Any] = {"seed": seed, "mode": mode, "ddim_steps": ddim_steps, "scenarios": {}}
    for sp in scenarios:
        sc = load_scenario(sp)
        events = _events(sc)
        run_mode = paper_mode(events) if mode == "paper" else mode
        entry: dict[str, Any] = {"file": str(sp), "events": events, "mode": run_mode}
        for model in models:
            if progress is not None:
                progress(f"{sc.name}: {model}")
            session = run_session(
                RunOptions(
                    mode=run_mode,
                    scenario=Path(sp),
                    seed=seed,
                    realtime=False,
                    sessions_dir=sessions_dir,
                    mode_options=track_options(sc) if run_mode == "track" else {},
                    overrides=_detector_overrides(model, weights.get(model), ddim_steps),
                )
            )
            entry[model] = session_metrics(session, events)
        res["scenarios"][sc.name] = entry
    if impedance is not None:
        if progress is not None:
            progress("Figure 15: variable against constant impedance")
        res["impedance"] = impedance_check(
            impedance,
            seed=seed,
            weights=weights.get("diffusion"),
            ddim_steps=ddim_steps,
            sessions_dir=sessions_dir,
        )
    return res
