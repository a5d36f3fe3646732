"""Session summary figures, computed incrementally from the recorder's batches.

A session may last ten minutes or more (600 000 rows at 1 kHz), so ``summary.json`` is never
computed by re-reading ``signals.parquet`` at close: :class:`SummaryAccumulator` folds every batch
into running sums as it is written, and :meth:`SummaryAccumulator.figures` turns them into the
summary at the end.

What is kept, and why:

* sums of squares per joint for the RMS figures (tracking error q - q_d, interaction torque τ_e);
  non-finite samples (q_d is NaN before the first plan, for example) are left out and counted, so
  one NaN does not turn the whole figure into NaN;
* the running maximum of the range-of-motion excursion beyond ``[q_min, q_max]``;
* the lateness ``late_s`` and tick duration ``tick_s`` of every tick as fixed-size log-spaced
  histograms (:class:`LogHistogram`: 1 ns to 10 s, 200 bins a decade, 16 kB each), plus the exact
  maximum. Memory stays the same however long the session runs; a percentile is the centre of its
  bin, within 0.6 % of the value at that rank (1 ns absolute below 1 ns), far finer than the
  lateness figures need;
* counts: ticks, overruns, label_anomaly ticks, missing tick indices (gaps), events by kind.

All figures are SI except the ``*_deg`` ones, which are for people reading the summary.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exoapp.runtime.signals import SLICES

F64 = NDArray[np.float64]

SAFETY_PREFIX = "safety."
MAX_SAFETY_EVENTS = 1000  # summary.json keeps at most this many safety events (events.jsonl has all)
STOPPED_STATE = 3  # exoapp.control.safety.State.STOPPED (not imported: the recorder stays light)

HIST_LO_S = 1e-9  # s, lowest bin edge of the lateness and tick-duration histograms
HIST_LOG_LO = -9
HIST_DECADES = 10  # 1 ns to 10 s
HIST_BINS_PER_DECADE = 200  # bin ratio 1.0116: a bin's centre is within 0.58 % of its values


class LogHistogram:
    """Counts of non-negative durations (s) in log-spaced bins: fixed size, percentiles within 0.6 %.

    Bins span :data:`HIST_LO_S` to :data:`HIST_HI_S` with :data:`HIST_BINS_PER_DECADE` a decade
    (bin edges a ratio 10^(1/200) = 1.0116 apart), so the centre of a bin (geometric mean of its
    edges) is within 0.58 % of any value in it. Values below 1 ns (0 in ``--fast``, where the clock
    jumps to each deadline) share an underflow bin, which reports its largest value, values above
    10 s an overflow bin; the exact minimum and maximum are kept and bound every estimate. NaN is
    left out.
    """

    def __init__(self) -> None:
        self._n_bins = HIST_DECADES * HIST_BINS_PER_DECADE
        self.counts = np.zeros(self._n_bins + 2, dtype=np.int64)  # [underflow, bins..., overflow]
        self.n = 0
        self.min = math.inf
        self.max = -math.inf
        self._under_max = -math.inf  # the largest value in the underflow bin

    def add(self, values: F64 | float) -> None:
        x = np.asarray(values, dtype=np.float64)
        x = x[np.isfinite(x)]
        if len(x) == 0:
            return
        self.n += len(x)
        self.min = min(self.min, float(x.min()))
        self.max = max(self.max, float(x.max()))
        with np.errstate(divide="ignore", invalid="ignore"):
            pos = (np.log10(np.maximum(x, 0.0)) - HIST_LOG_LO) * HIST_BINS_PER_DECADE
        # -inf (x <= 0) and anything below 1 ns go to bin 0, above 10 s to the last.
        idx = np.clip(np.floor(pos), -1, self._n_bins).astype(np.int64) + 1
        self.counts += np.bincount(idx, minlength=len(self.counts))
        if self.counts[0]:
            under = x[idx == 0]
            if len(under):
                self._under_max = max(self._under_max, float(under.max()))

    def percentile(self, p: float) -> float:
        """The value at rank ``floor((n - 1)·p/100)`` (NumPy's lower rank), as its bin's centre."""
        if self.n == 0:
            return math.nan
        rank = math.floor((self.n - 1) * p / 100.0)
        b = int(np.searchsorted(np.cumsum(self.counts), rank, side="right"))
        if b == 0:
            value = self._under_max  # underflow: below 1 ns
        elif b > self._n_bins:
            value = self.max  # overflow: above 10 s
        else:
            value = 10.0 ** (HIST_LOG_LO + (b - 0.5) / HIST_BINS_PER_DECADE)
        return min(max(value, self.min), self.max)


def _col(rows: F64, name: str) -> F64:
    return rows[:, SLICES[name].start]


def _finite(x: float) -> float | None:
    """JSON has no NaN: an undefined figure is written as null."""
    return float(x) if math.isfinite(x) else None


def _finite_list(x: F64) -> list[float | None]:
    return [_finite(float(v)) for v in x]


class SummaryAccumulator:
    """Running statistics of a session; ``update`` per batch, ``add_event`` per event.

    ``q_limits_rad`` is ``(q_min, q_max)`` for the five joints; without it the range-of-motion
    figure is ``None`` (unknown), not 0 (no violation).
    """

    def __init__(self, q_limits_rad: tuple[F64, F64] | None = None) -> None:
        if q_limits_rad is not None:
            lo, hi = (np.asarray(v, dtype=np.float64).reshape(-1) for v in q_limits_rad)
            if lo.shape != (5,) or hi.shape != (5,):
                raise ValueError(f"q_limits_rad must be two arrays of 5, got {lo.shape}, {hi.shape}")
            self._limits: tuple[F64, F64] | None = (lo, hi)
        else:
            self._limits = None
        self.ticks = 0
        self.t_first = math.nan
        self.t_last = math.nan
        self.tick_first = -1
        self.tick_last = -1
        self.tick_gaps = 0  # tick indices missing from the recorded sequence
        self.missed = 0
        self.label_anomaly_ticks = 0
        self._err_sq = np.zeros(5)
        self._err_n = np.zeros(5, dtype=np.int64)
        self._tau_sq = np.zeros(5)
        self._tau_n = np.zeros(5, dtype=np.int64)
        self._rom_max = np.zeros(5)
        self._q_lo = np.full(5, np.inf)  # range of motion reached while the mode is in control
        self._q_hi = np.full(5, -np.inf)
        self._stop_t0 = math.nan  # the first tick in the compliant hold (safety state STOPPED)
        self._stop_qd_max = np.zeros(5)  # the fastest |q̇| per joint in the hold and its release
        self._w_sum = 0.0
        self._w_n = 0
        self._score_sum = 0.0
        self._score_n = 0
        self._late = LogHistogram()
        self._tick_s = LogHistogram()
        self._ctrl_s = LogHistogram()
        self.events = 0
        self.events_by_kind: dict[str, int] = {}
        self.safety_events: list[dict[str, Any]] = []

    def update(self, rows: F64) -> None:
        """Fold one batch of tick rows (n, N_COLUMNS) into the running figures."""
        n = len(rows)
        if n == 0:
            return
        t = _col(rows, "t")
        tick = _col(rows, "tick").astype(np.int64)
        if self.ticks == 0:
            self.t_first = float(t[0])
            self.tick_first = int(tick[0])
            prev = int(tick[0]) - 1
        else:
            prev = self.tick_last
        steps = np.diff(tick, prepend=prev)
        self.tick_gaps += int(np.sum(np.clip(steps - 1, 0, None)))
        self.t_last = float(t[-1])
        self.tick_last = int(tick[-1])
        self.ticks += n

        q = rows[:, SLICES["q"]]
        err = q - rows[:, SLICES["q_d"]]
        # Tracking is judged while the mode is in control (safety state OK or CLAMPED), not during
        # the closing safe stop, when q_d is frozen and the arm is lowered on purpose.
        active = _col(rows, "safety_state") <= 1
        ok = np.isfinite(err) & active[:, None]
        self._err_sq += np.sum(np.where(ok, err, 0.0) ** 2, axis=0)
        self._err_n += np.sum(ok, axis=0)
        stopped = _col(rows, "safety_state") == STOPPED_STATE
        if stopped.any():
            if math.isnan(self._stop_t0):
                self._stop_t0 = float(t[stopped][0])
            qd = np.abs(rows[stopped][:, SLICES["qd"]])
            self._stop_qd_max = np.fmax(self._stop_qd_max, np.fmax.reduce(qd, axis=0))  # NaN-safe
        qa = np.where(np.isfinite(q) & active[:, None], q, np.nan)
        if active.any():
            with np.errstate(invalid="ignore"):
                self._q_lo = np.fmin(self._q_lo, np.fmin.reduce(qa, axis=0))
                self._q_hi = np.fmax(self._q_hi, np.fmax.reduce(qa, axis=0))
        tau = rows[:, SLICES["tau_e"]]
        ok = np.isfinite(tau)
        self._tau_sq += np.sum(np.where(ok, tau, 0.0) ** 2, axis=0)
        self._tau_n += np.sum(ok, axis=0)
        if self._limits is not None:
            lo, hi = self._limits
            beyond = np.maximum(q - hi, lo - q)  # > 0 only outside the range
            self._rom_max = np.fmax(self._rom_max, np.fmax.reduce(beyond, axis=0))  # NaN-safe

        score = _col(rows, "anomaly_score")
        ok = np.isfinite(score)
        self._score_sum += float(np.sum(score[ok]))
        self._score_n += int(np.sum(ok))
        w = _col(rows, "w")
        ok = np.isfinite(w) & active
        self._w_sum += float(np.sum(w[ok]))
        self._w_n += int(np.sum(ok))
        self.missed += int(np.count_nonzero(_col(rows, "overrun")))
        self.label_anomaly_ticks += int(np.count_nonzero(_col(rows, "label_anomaly")))
        self._late.add(_col(rows, "late_s"))
        self._tick_s.add(_col(rows, "tick_s"))
        self._ctrl_s.add(_col(rows, "ctrl_s"))

    def add_event(self, event: dict[str, Any]) -> None:
        """Count an event; keep the safety ones (kind ``safety.*``) for the summary."""
        kind = str(event.get("kind", ""))
        self.events += 1
        self.events_by_kind[kind] = self.events_by_kind.get(kind, 0) + 1
        if kind.startswith(SAFETY_PREFIX) and len(self.safety_events) < MAX_SAFETY_EVENTS:
            self.safety_events.append(dict(event))

    def period_s(self) -> float:
        """The tick period, from time and tick index (robust to dropped rows); NaN below 2 ticks."""
        if self.ticks < 2 or self.tick_last == self.tick_first:
            return math.nan
        return (self.t_last - self.t_first) / (self.tick_last - self.tick_first)

    def figures(self) -> dict[str, Any]:
        """The computed part of ``summary.json`` (JSON-ready: NaN becomes null)."""
        dt = self.period_s()
        duration = 0.0 if self.ticks == 0 else self.t_last - self.t_first + (dt if math.isfinite(dt) else 0.0)
        late, tick_s = self._late, self._tick_s

        def f32(x: float) -> float | None:
            # 7 significant digits (2e-4, not 0.00019999999494757503), as the float32 columns hold.
            return _finite(float(f"{x:.7g}"))

        def pct(h: LogHistogram, p: float) -> float | None:
            return f32(h.percentile(p)) if h.n else None

        def top(h: LogHistogram) -> float | None:
            return f32(h.max) if h.n else None

        def rms(sq: F64, n: NDArray[np.int64], scale: float = 1.0) -> list[float | None]:
            with np.errstate(invalid="ignore", divide="ignore"):
                return _finite_list(np.sqrt(sq / n) * scale)

        rom = None if self._limits is None else _finite_list(np.degrees(self._rom_max))
        return {
            "duration_s": float(duration),
            "ticks": self.ticks,
            "period_s": _finite(dt),
            "tick_first": self.tick_first if self.ticks else None,
            "tick_last": self.tick_last if self.ticks else None,
            "tick_gaps": self.tick_gaps,
            "loop": {
                "late_p50_s": pct(late, 50),
                "late_p99_s": pct(late, 99),
                "late_max_s": top(late),
                "missed": self.missed,
                "tick_p50_s": pct(tick_s, 50),
                "tick_p99_s": pct(tick_s, 99),
                "tick_max_s": top(tick_s),
                "ctrl_p50_s": pct(self._ctrl_s, 50),
                "ctrl_p99_s": pct(self._ctrl_s, 99),
                "ctrl_max_s": top(self._ctrl_s),
            },
            "tracking_rmse_deg": rms(self._err_sq, self._err_n, 180.0 / math.pi),
            "rom_violation_max_deg": rom,
            "tau_e_rms_Nm": rms(self._tau_sq, self._tau_n),
            "anomaly_score_mean": _finite(self._score_sum / self._score_n) if self._score_n else None,
            "w_mean": _finite(self._w_sum / self._w_n) if self._w_n else None,
            "rom_limits_deg": None
            if self._limits is None
            else {
                "min": _finite_list(np.degrees(self._limits[0])),
                "max": _finite_list(np.degrees(self._limits[1])),
            },
            "rom_reached_deg": {
                "min": _finite_list(np.degrees(self._q_lo)),
                "max": _finite_list(np.degrees(self._q_hi)),
            },
            "label_anomaly_fraction": self.label_anomaly_ticks / self.ticks if self.ticks else None,
            "hold": None
            if math.isnan(self._stop_t0)
            else {
                "duration_s": float(self.t_last - self._stop_t0 + (dt if math.isfinite(dt) else 0.0)),
                "qd_max_rad_s": _finite_list(self._stop_qd_max),
            },
            "events": self.events,
            "events_by_kind": dict(sorted(self.events_by_kind.items())),
            "safety_events": list(self.safety_events),
        }
