"""``exoapp report SESSION``: the therapist's view of one session, as an offline HTML page.

What the patient did (range of motion, the joints against their reference), where the robot
helped (interaction torque, the impedance weighting w(s) the anomaly score set) and where it had
to step in (safety events, the safe stops shaded). Everything comes from the session folder
through :mod:`exoapp.sessions.readers`; nothing is recomputed that ``summary.json`` already
states, so the report's key figures are the summary's.

The page is written to a temporary folder beside the target and renamed into place, so an
interrupted build never leaves a half-written report where a complete one was.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from exoapp.backends.sim.motion import MIRROR_SIGN  # the mirroring mode's own map
from exoapp.config import TABLE3_Q_MAX_DEG, TABLE3_Q_MIN_DEG
from exoapp.errors import SessionError
from exoapp.report import plots
from exoapp.report.html import Page, fmt, fmt_joints
from exoapp.sessions import readers

N_JOINTS = 5
SAFETY_STOPPING = 2  # exoapp.control.safety: 0 ok, 1 clamped, 2 stopping, 3 stopped
MAX_EVENT_ROWS = 200
REPORT_FILE = "index.html"


def _joint_cols(name: str) -> list[str]:
    return [f"{name}_{i}" for i in range(1, N_JOINTS + 1)]


COLUMNS = [
    "t",
    "tick",
    *_joint_cols("q"),
    *_joint_cols("q_d"),
    *_joint_cols("q_r"),
    *_joint_cols("q_h"),
    *_joint_cols("tau_e"),
    "anomaly_score",
    "w",
    "safety_state",
    "label_anomaly",
]


@dataclass
class Report:
    """What a build wrote: the page, its figures and its key figures (also in ``report.json``)."""

    path: Path
    figures: list[str]
    key: dict[str, Any]
    build_s: float = 0.0


def _stack(sig: dict[str, Any], name: str) -> np.ndarray:
    return np.column_stack([sig[c] for c in _joint_cols(name)])


def _deg(x: np.ndarray) -> np.ndarray:
    return np.degrees(x)


class _Data:
    """The session's signals and files, read once."""

    def __init__(self, session: Path) -> None:
        self.session = session
        self.summary = readers.read_summary(session)
        self.meta = readers.read_meta(session)
        self.events = readers.read_events(session)
        try:
            self.config = readers.read_config(session)
        except SessionError:
            self.config = {}
        sig = readers.signals_numpy(session, COLUMNS)
        if len(sig["t"]) == 0:
            raise SessionError(f"{session}: the session recorded no ticks", hint="nothing to report")
        self.t = sig["t"] - sig["t"][0]
        self.t0 = float(sig["t"][0])
        self.tick = sig["tick"]
        self.q = _stack(sig, "q")
        self.q_d = _stack(sig, "q_d")
        self.q_r = _stack(sig, "q_r")
        self.q_h = _stack(sig, "q_h")
        self.tau_e = _stack(sig, "tau_e")
        self.score = sig["anomaly_score"]
        self.w = sig["w"]
        self.safety = sig["safety_state"]
        self.label = sig["label_anomaly"].astype(bool)
        self.mode = str(self.summary.get("mode") or self.meta.get("mode") or "?")
        self.mode_summary = self.summary.get("mode_summary") or {}
        self.stopping = plots.spans(self.t, self.safety >= SAFETY_STOPPING)
        self.labelled = plots.spans(self.t, self.label)
        det = self.config.get("detector") or {}
        self.detector_on = bool(det.get("enabled"))
        ctrl = self.config.get("controller") or {}
        # w(s) falls from λ1+λ2 (no anomaly) towards λ2-λ1; the detector "steps in" below λ2.
        self.w_mid = float(ctrl.get("lambda2", 1.5))
        self.alarms = plots.spans(self.t, self.w < self.w_mid) if self.detector_on else []

    def rel(self, t_abs: float) -> float:
        return float(t_abs) - self.t0


# --- figures ------------------------------------------------------------------------------------


def _fig_rom(d: _Data, path: Path) -> Path:
    s = d.summary
    reached = s.get("rom_reached_deg") or {}
    limits = s.get("rom_limits_deg") or {}
    fig, ax = plots.figure(1, 1, height=3.0)
    ax = ax[0, 0]
    for j in range(N_JOINTS):
        y = N_JOINTS - 1 - j
        lo3, hi3 = TABLE3_Q_MIN_DEG[j], TABLE3_Q_MAX_DEG[j]
        ax.barh(
            y,
            hi3 - lo3,
            left=lo3,
            height=0.8,
            color="#e8e8e8",
            edgecolor=plots.GREY,
            label="Table 3 (robot)" if j == 0 else None,
        )
        lo_p, hi_p = (limits.get("min") or [None] * 5)[j], (limits.get("max") or [None] * 5)[j]
        if lo_p is not None and hi_p is not None:
            ax.barh(
                y,
                hi_p - lo_p,
                left=lo_p,
                height=0.8,
                fill=False,
                edgecolor="black",
                lw=1.5,
                ls="--",
                label="prescribed (session)" if j == 0 else None,
            )
        lo_r, hi_r = (reached.get("min") or [None] * 5)[j], (reached.get("max") or [None] * 5)[j]
        if lo_r is not None and hi_r is not None:
            ax.barh(
                y,
                max(hi_r - lo_r, 0.3),
                left=lo_r,
                height=0.4,
                color=plots.MEASURED,
                label="reached" if j == 0 else None,
            )
            ax.text(hi_r + 2, y, f"{round(lo_r)}° to {round(hi_r)}°", va="center", fontsize=8)
    ax.set_yticks(range(N_JOINTS), [f"joint {N_JOINTS - i}" for i in range(N_JOINTS)])
    ax.set_xlabel("joint angle (deg)")
    ax.set_title("Range of motion reached while the robot was in control")
    ax.legend(loc="lower right", fontsize=8, ncols=3)
    ax.grid(axis="x", alpha=0.3)
    return plots.save(fig, path)


def _shade_common(ax: Any, d: _Data, legend: bool) -> None:
    plots.shade(ax, d.stopping, "#d62728", "safety stop / hold" if legend else None)


def _fig_angles(
    d: _Data,
    path: Path,
    series: tuple[tuple[np.ndarray, str, str, str], ...],
    title: str,
    shade_legend: bool,
) -> Path:
    """One panel per joint of angle signals (n x 5 rad: colour, label, line style), in degrees."""
    fig, axes = plots.figure(N_JOINTS, 1, height=1.7, sharex=True)
    for j in range(N_JOINTS):
        ax = axes[j, 0]
        for y, colour, label, ls in series:
            ax.plot(*plots.envelope(d.t, _deg(y[:, j])), color=colour, lw=0.9, ls=ls, label=label)
        _shade_common(ax, d, shade_legend and j == 0)
        ax.set_ylabel(f"joint {j + 1} (deg)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8, ncols=len(series) + int(shade_legend))
    axes[0, 0].set_title(title)
    axes[-1, 0].set_xlabel("time (s)")
    return plots.save(fig, path)


def _fig_joints(d: _Data, path: Path) -> Path:
    series = (
        (d.q_r, plots.REFERENCE, "q_r reference (mode)", "--"),
        (d.q_d, plots.DESIRED, "q_d desired (refined)", "-"),
        (d.q, plots.MEASURED, "q measured", "-"),
    )
    return _fig_angles(d, path, series, "Joint angles: measured against desired and reference", True)


def _fig_torque(d: _Data, path: Path) -> Path:
    fig, axes = plots.figure(N_JOINTS, 1, height=1.4, sharex=True)
    for j in range(N_JOINTS):
        ax = axes[j, 0]
        ax.plot(*plots.envelope(d.t, d.tau_e[:, j]), color=plots.MEASURED, lw=0.8)
        plots.shade(ax, d.labelled, plots.SHADE_LABEL, "scenario event" if j == 0 else None)
        _shade_common(ax, d, j == 0)
        ax.set_ylabel(f"j{j + 1} (N·m)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_title("Interaction torque between the arm and the robot (τ_e)")
    if d.labelled or d.stopping:
        axes[0, 0].legend(loc="upper right", fontsize=8, ncols=2)
    axes[-1, 0].set_xlabel("time (s)")
    return plots.save(fig, path)


def _fig_anomaly(d: _Data, path: Path) -> Path:
    fig, axes = plots.figure(2, 1, height=2.0, sharex=True)
    a, b = axes[0, 0], axes[1, 0]
    for ax in (a, b):
        plots.shade(ax, d.labelled, plots.SHADE_LABEL, "scenario event" if ax is a else None)
        plots.shade(ax, d.alarms, plots.SHADE_DETECTOR, "detector: w(s) below λ₂" if ax is a else None)
        ax.grid(alpha=0.3)
    a.plot(*plots.envelope(d.t, d.score), color=plots.MEASURED, lw=0.8)
    a.set_ylabel("anomaly score s")
    title = "Anomaly score and impedance weighting"
    if not d.detector_on:
        title += " (no live detector in this session: s = 0, w constant)"
    a.set_title(title)
    if d.labelled or d.alarms:
        a.legend(loc="upper right", fontsize=8, ncols=2)
    b.plot(*plots.envelope(d.t, d.w), color=plots.DESIRED, lw=0.9)
    b.set_ylabel("w(s)")
    b.set_xlabel("time (s)")
    return plots.save(fig, path)


def _safety_events(d: _Data) -> list[dict[str, Any]]:
    return [e for e in d.events if str(e.get("kind", "")).startswith("safety.")]


def _fig_safety(d: _Data, path: Path) -> Path:
    fig, ax = plots.figure(1, 1, height=2.2, left=1.3)
    ax = ax[0, 0]
    t, st = plots.envelope(d.t, d.safety.astype(np.float64))
    ax.step(t, st, where="post", color=plots.MEASURED, lw=1.0)
    ax.set_yticks([0, 1, 2, 3], ["ok", "clamped", "stopping", "stopped (hold)"])
    ax.set_ylim(-0.4, 3.4)
    for e in _safety_events(d)[:MAX_EVENT_ROWS]:
        ax.axvline(d.rel(e.get("t", 0.0)), color="#d62728", lw=0.8, alpha=0.6)
    ax.set_xlim(0, max(float(d.t[-1]), 1e-3))
    ax.set_title(f"Safety state; red lines: the {len(_safety_events(d))} safety events")
    ax.set_xlabel("time (s)")
    ax.grid(alpha=0.3)
    return plots.save(fig, path)


def _fig_mirror(d: _Data, path: Path) -> Path:
    series = (
        (d.q_h * MIRROR_SIGN, plots.HEALTHY, "healthy side, mirrored (intention)", "-"),
        (d.q, plots.MEASURED, "affected side q", "-"),
    )
    title = "Mirroring: the healthy side's intention against the affected side"
    return _fig_angles(d, path, series, title, False)


def _passive_lifts(
    d: _Data, ps: dict[str, Any]
) -> tuple[list[dict[str, Any]], np.ndarray, list[np.ndarray], list[int]]:
    """Per costed repetition, its row and its lift's q_d on the task joints (from the signals)."""
    pc = d.config.get("passive") or {}
    joints = [int(j) - 1 for j in pc.get("joints", (1, 2, 4))]
    period = float(d.summary.get("period_s") or 0.001)
    n_cycle = round(float(ps.get("cycle_s") or 7.0) / period)
    n_lift = round(float(pc.get("lift_s", 3.5)) / period)
    rows = [r for r in ps.get("cycles") or [] if isinstance(r, dict) and "cost" in r]
    k = d.tick - d.tick[0]
    lifts = []
    for r in rows:
        c = int(r.get("cycle", -1))
        sel = (k >= c * n_cycle) & (k <= c * n_cycle + n_lift)
        lifts.append(_deg(d.q_d[sel][:, joints]))
    return rows, np.arange(n_lift + 1) * period, lifts, joints


def _fig_passive(d: _Data, ps: dict[str, Any], dist_path: Path, cost_path: Path) -> list[Path]:
    rows, tl, lifts, joints = _passive_lifts(d, ps)
    fig, axes = plots.figure(1, len(joints), height=3.4, width=11.0, top=0.75, bottom=0.55)
    cmap = plots.colormap("viridis")
    n = max(len(rows), 1)
    best = int(np.argmin([r["cost"] for r in rows])) if rows else -1
    finals = [i for i, r in enumerate(rows) if r.get("kind") == "final"]
    group = finals or list(range(max(0, len(rows) - 10), len(rows)))
    for c, j in enumerate(joints):
        ax = axes[0, c]
        for i, y in enumerate(lifts):
            if len(y):
                ax.plot(tl[: len(y)], y[:, c], color=cmap(i / max(n - 1, 1)), lw=0.6, alpha=0.5)
        same = [lifts[i] for i in group if len(lifts[i]) == len(tl)]
        if same:
            stack = np.stack([y[:, c] for y in same])
            mu, sd = stack.mean(axis=0), stack.std(axis=0)
            ax.fill_between(tl, mu - 2 * sd, mu + 2 * sd, color="#d62728", alpha=0.15, lw=0)
            ax.plot(tl, mu, color="#d62728", lw=2.0, label="mean ± 2σ, " + ("final" if finals else "last 10"))
        if best >= 0 and len(lifts[best]):
            ax.plot(
                tl[: len(lifts[best])],
                lifts[best][:, c],
                color="black",
                ls="--",
                lw=1.4,
                label="lowest-cost repetition",
            )
        ax.set_title(f"joint {j + 1}")
        ax.set_xlabel("time in the lift (s)")
        ax.grid(alpha=0.3)
        if not lifts:
            plots.no_data(ax, "no repetition was costed")
    axes[0, 0].set_ylabel("assistance q_d (deg)")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle("Assistance per repetition (early: purple, late: yellow), as in the paper's Figure 19")
    out = [plots.save(fig, dist_path)]

    fig, axes = plots.figure(2, 1, height=2.0, sharex=True)
    a, b = axes[0, 0], axes[1, 0]
    kinds = sorted({str(r.get("kind")) for r in rows})
    for kind, marker in zip(kinds, "osD^v*", strict=False):
        idx = [i for i, r in enumerate(rows) if str(r.get("kind")) == kind]
        a.plot(idx, [rows[i]["cost"] for i in idx], marker, ms=4, label=kind)
        b.plot(idx, [rows[i].get("rmse_deg", math.nan) for i in idx], marker, ms=4, label=kind)
    a.set_ylabel("cost S (eq. 33)")
    a.set_title("Cost and tracking error per repetition")
    b.set_ylabel("RMSE (deg)")
    b.set_xlabel("repetition")
    for ax in (a, b):
        ax.grid(alpha=0.3)
    if kinds:
        a.legend(fontsize=8, ncols=len(kinds))
    else:
        plots.no_data(a, "no repetition was costed")
    out.append(plots.save(fig, cost_path))
    return out


# The figures every session gets, in page order: file, drawing, heading, anchor, caption, alt text.
SECTIONS: tuple[tuple[str, Callable[[_Data, Path], Path], str, str, str, str], ...] = (
    (
        "rom.png",
        _fig_rom,
        "Range of motion",
        "rom",
        "Grey: the robot's range (Table 3). Dashed: the range prescribed for this session. "
        "Blue: what the patient reached while the robot was in control.",
        "range of motion per joint",
    ),
    (
        "joints.png",
        _fig_joints,
        "Joint angles",
        "joints",
        "Measured q against the desired q_d (after refinement) and the mode's reference q_r. "
        "Red shading: the safety layer stopped the motion and held the arm.",
        "joint angles",
    ),
    (
        "torque.png",
        _fig_torque,
        "Interaction torque",
        "torque",
        "The torque between the patient's arm and the robot; orange: scenario events.",
        "interaction torque",
    ),
    (
        "anomaly.png",
        _fig_anomaly,
        "Anomaly score and w(s)",
        "anomaly",
        "Top: the anomaly score s. Bottom: the impedance weighting w(s) it sets (lower: more compliant). "
        "Orange: scenario events; blue: the detector stepped in (w below λ₂).",
        "anomaly score and w",
    ),
    (
        "safety.png",
        _fig_safety,
        "Safety events",
        "safety",
        "The safety layer's state over the session, each safety event a red line.",
        "safety state",
    ),
)


# --- the page -----------------------------------------------------------------------------------


def key_figures(d: _Data) -> dict[str, Any]:
    """The session's key figures, as the summary states them (``report.json``, the top table)."""
    s = d.summary
    loop = s.get("loop") or {}
    safety = _safety_events(d)
    stops = [e for e in safety if e.get("kind") == "safety.stopped"]
    interventions = [e for e in stops if "end of session" not in str(e.get("message", ""))]
    key: dict[str, Any] = {
        "session": d.session.name,
        "mode": d.mode,
        "status": s.get("status"),
        "started": s.get("created") or d.meta.get("created"),
        "duration_s": s.get("duration_s"),
        "stopped_by": s.get("stopped_by"),
        "backend": s.get("backend") or d.meta.get("backend"),
        "clock": s.get("clock") or d.meta.get("clock"),
        "scenario": s.get("scenario") or d.meta.get("scenario"),
        "patient": (d.mode_summary.get("passive") or {}).get("patient") or s.get("patient"),
        "tracking_rmse_deg": s.get("tracking_rmse_deg"),
        "rom_reached_deg": s.get("rom_reached_deg"),
        "rom_violation_max_deg": s.get("rom_violation_max_deg"),
        "tau_e_rms_Nm": s.get("tau_e_rms_Nm"),
        "anomaly_score_mean": s.get("anomaly_score_mean"),
        "w_mean": s.get("w_mean"),
        "safety_events": len(safety),
        "safety_interventions": len(interventions),
        "missed_deadlines": loop.get("missed"),
        "late_p99_s": loop.get("late_p99_s"),
    }
    ps = d.mode_summary.get("passive")
    if isinstance(ps, dict):
        key["passive_repetitions"] = ps.get("repetitions")
        key["passive_normalized"] = ps.get("normalized")
    ms = d.mode_summary.get("mirror")
    if isinstance(ms, dict):
        key["mirror_tracking_rmse_deg"] = ms.get("tracking_rmse_deg")
    return key


def _key_table(page: Page, key: dict[str, Any]) -> None:
    rom = key.get("rom_reached_deg") or {}
    lo, hi = rom.get("min") or [], rom.get("max") or []
    rom_txt = (
        ", ".join(
            f"{fmt(a if a is None else round(a), 'd')} to {fmt(b if b is None else round(b), 'd')}"
            for a, b in zip(lo, hi, strict=False)
        )
        if lo and hi
        else "–"
    )
    status = str(key.get("status"))
    if key.get("stopped_by"):
        status += f", ended by: {key['stopped_by']}"
    if key.get("safety_interventions"):
        status += f" (the safety layer stopped it {key['safety_interventions']}×)"
    rows: list[tuple[str, str]] = [
        ("mode", str(key["mode"])),
        ("status", status),
        ("started", str(key.get("started") or "–")),
        ("duration", fmt(key.get("duration_s"), ".1f", "s")),
        (
            "backend / clock / scenario",
            f"{key.get('backend') or '–'} / {key.get('clock') or '–'} / {key.get('scenario') or '–'}",
        ),
        ("patient", str(key.get("patient") or "–")),
        ("tracking RMSE, joints 1-5 (deg)", fmt_joints(key.get("tracking_rmse_deg"))),
        ("range of motion reached, joints 1-5 (deg)", rom_txt),
        ("worst excursion past the range, joints 1-5 (deg)", fmt_joints(key.get("rom_violation_max_deg"))),
        ("interaction torque RMS, joints 1-5 (N·m)", fmt_joints(key.get("tau_e_rms_Nm"))),
        (
            "mean anomaly score / mean w(s)",
            f"{fmt(key.get('anomaly_score_mean'), '.3f')} / {fmt(key.get('w_mean'), '.2f')}",
        ),
        ("safety events", str(key.get("safety_events"))),
        ("missed 1 kHz deadlines", str(key.get("missed_deadlines"))),
    ]
    if "passive_repetitions" in key:
        norm = key.get("passive_normalized") or {}
        rows.append(("repetitions (passive following)", str(key.get("passive_repetitions"))))
        rows.append(
            (
                "individualized / original assistance: RMSE, score, cost",
                ", ".join(fmt(norm.get(k), ".3f") for k in ("rmse_deg", "score", "cost"))
                if norm
                else "not measured yet",
            )
        )
    if "mirror_tracking_rmse_deg" in key:
        rows.append(
            (
                "RMSE against the mirrored intention, joints 1-5 (deg)",
                fmt_joints(key["mirror_tracking_rmse_deg"]),
            )
        )
    page.heading("Key figures", "key")
    page.table(["figure", "value"], rows, table_id="key-figures")


def _events_table(page: Page, d: _Data) -> None:
    ev = _safety_events(d)
    if not ev:
        page.para("No safety event: the robot never had to step in.", cls="ok")
        return
    rows = [
        (fmt(d.rel(e.get("t", 0.0)), ".3f"), str(e.get("kind")), str(e.get("message", "")))
        for e in ev[:MAX_EVENT_ROWS]
    ]
    page.table(["t (s)", "event", "message"], rows, table_id="safety-events")
    if len(ev) > MAX_EVENT_ROWS:
        page.para(f"… and {len(ev) - MAX_EVENT_ROWS} more in events.jsonl.", cls="note")


def _write(d: _Data, out: Path, progress: Callable[[str], None] | None) -> tuple[list[str], dict[str, Any]]:
    say = progress or (lambda _m: None)
    key = key_figures(d)
    page = Page(
        f"Session report: {d.session.name}",
        f"{d.mode} · {fmt(key.get('duration_s'), '.1f')} s · status {key.get('status')}"
        + (f" · patient {key['patient']}" if key.get("patient") else ""),
    )
    _key_table(page, key)
    figs: list[str] = []

    def add(file: str, caption: str, alt: str) -> None:
        figs.append(file)
        page.figure(file, caption, alt)

    for file, draw, heading, anchor, caption, alt in SECTIONS:
        say(heading.lower())
        draw(d, out / file)
        page.heading(heading, anchor)
        add(file, caption, alt)
    _events_table(page, d)  # under the safety figure, the last of SECTIONS
    ps = d.mode_summary.get("passive")
    if isinstance(ps, dict):
        say("passive following")
        _fig_passive(d, ps, out / "passive_assistance.png", out / "passive_cost.png")
        page.heading("Passive following: the assistance per repetition", "passive")
        add(
            "passive_assistance.png",
            "Every costed repetition's assistance trajectory q_d over the lift. Red: mean "
            "± 2σ of the final repetitions (or the last 10); black dashed: the repetition with the lowest "
            "cost.",
            "assistance per repetition",
        )
        add(
            "passive_cost.png",
            "The cost of eq. (33) and the tracking RMSE of each repetition, by phase.",
            "cost per repetition",
        )
    if d.mode == "mirror" or isinstance(d.mode_summary.get("mirror"), dict):
        say("mirroring")
        _fig_mirror(d, out / "mirror.png")
        page.heading("Mirroring", "mirror")
        add(
            "mirror.png",
            "The healthy side's motion, mirrored into the affected arm's convention, against the "
            "affected side.",
            "healthy-side intention against the affected side",
        )
    page.para(
        f"Made by exoapp report from {d.session.name} (summary.json, signals.parquet, events.jsonl). "
        "For every signal in 3D, open the recording: exoapp view " + d.session.name,
        cls="note",
    )
    (out / REPORT_FILE).write_text(page.render(), encoding="utf-8")
    (out / "report.json").write_text(json.dumps({"key": key, "figures": figs}, indent=1), encoding="utf-8")
    return figs, key


def publish(tmp: Path, out: Path) -> None:
    """Swap a finished build into place: an old report is replaced only once the new one is whole."""
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{time.time_ns()}")
        out.rename(old)
    tmp.rename(out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def build_session_report(
    session: Path, out: Path | None = None, progress: Callable[[str], None] | None = None
) -> Report:
    """Read ``session`` and write its report to ``out`` (default ``SESSION/report``)."""
    t_start = time.perf_counter()
    session = Path(session)
    d = _Data(session)
    out = Path(out) if out is not None else session / "report"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        figs, key = _write(d, tmp, progress)
        publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return Report(out / REPORT_FILE, figs, key, build_s=time.perf_counter() - t_start)
