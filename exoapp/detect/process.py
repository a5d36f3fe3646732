"""The live detector with its scoring in a worker process (``--realtime``).

:class:`~exoapp.detect.live.LiveDetector` scores in a thread of the control process: cheap in
``--fast`` (inline, deterministic), but under ``--realtime`` a torch forward and backward pass holds
the GIL for milliseconds at a time and the 1 kHz task waits behind it (docs/runtime.md). This class
keeps the same interface for the loop and the modes (``push``, ``score``, ``grad_tau_e``,
``worker``) and moves only the scoring to a worker process (exoapp/runtime/worker_proc.py):

* ``push`` (in the tick) averages the 21 channels exactly as LiveDetector does and writes each
  finished sample into the inbox's ring (shared memory, seqlocked), then takes the newest score
  from the outbox when one has arrived;
* the worker process loads the same scorer from the same config, scores the newest window every
  ``1 / detector.rate_hz`` and publishes ``score`` and ``grad_tau_e``; a non-finite score raises
  there and is reported;
* ``worker`` is a light watchdog in the parent (woken 10 times a second) that raises
  :class:`DetectorError` when the process has failed or fell silent, so the loop's worker-failure
  path makes the safe stop, as with LiveDetector.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from exoapp.detect.live import DetectorError, SampleAverager, load_scorer
from exoapp.detect.windows import L_S, N_C, ticks_per_sample
from exoapp.modes.base import Worker

SILENT_S = 2.0  # no new score for this long while scoring runs: the worker is gone
STARTUP_S = 10.0  # the first score may take this long after the first full window (torch warm-up)


class _Scoring:
    """The worker-process side: the scorer of the session's config, one window per step."""

    def __init__(self, config: dict[str, Any], log_event: Any) -> None:
        d = config["detector"]
        self.scorer = load_scorer(
            d["model"],
            d["weights"] or None,
            ddim_steps=d["ddim_steps"],
            fixed_noise=d["fixed_noise"],
            threads=1,
        )
        self.window = np.empty((L_S, N_C))
        self.n = 0

    def step(self, inbox: dict[str, np.ndarray], out: dict[str, np.ndarray]) -> None:
        c = int(inbox["count"][0])
        if c < L_S:
            return
        h = c % L_S
        np.copyto(self.window, inbox["ring"][h : h + L_S])
        s, g = self.scorer.score_and_grad(self.window)
        if not math.isfinite(s) or not np.all(np.isfinite(g)):
            raise DetectorError(f"anomaly score {s} (non-finite window or model)")
        self.n += 1
        out["score"][0] = s
        out["grad"][...] = g
        out["n"][0] = self.n

    def final(self) -> dict[str, Any]:
        return {"scored": self.n}


def factory(config: dict[str, Any], log_event: Any) -> _Scoring:
    return _Scoring(config, log_event)


class ProcessLiveDetector:
    """LiveDetector's interface, scoring in a worker process."""

    def __init__(self, cfg: Any, log_event: Any) -> None:
        from exoapp.config import to_dict
        from exoapp.runtime.worker_proc import ProcessWorker

        d = cfg.detector
        probe = load_scorer(d.model, d.weights or None, ddim_steps=d.ddim_steps, fixed_noise=d.fixed_noise)
        self.k = ticks_per_sample(cfg.loop.rate_hz, probe.sample_rate_hz)
        del probe  # the weights load in this process too, so a bad file fails before the session
        self.proc = ProcessWorker(
            "detector",
            "exoapp.detect.process:factory",
            {"detector": to_dict(d)},
            {"ring": (2 * L_S, N_C), "count": (1,)},
            {"score": (1,), "grad": (5,), "n": (1,)},
            1.0 / d.rate_hz,
            log_event,
        )
        self._avg = SampleAverager(self.k)
        self._count = 0
        self._ring = self.proc.inbox.fields["ring"]
        self._ctr = self.proc.inbox.fields["count"]
        self._out = self.proc.outbox.empty_like()
        self._seq = -1
        self._last_n = 0.0
        self._last_new = time.monotonic()
        self.score = 0.0
        self.grad_tau_e = np.zeros(5)
        self.scored = 0
        self.worker = Worker("detector-wd", 0.1, self._watch)

    def push(self, s: Any) -> None:
        if self._avg.add(s):
            h = self._count % L_S
            self.proc.inbox.begin()
            self._ring[h] = self._avg.sample
            self._ring[h + L_S] = self._avg.sample
            self._count += 1
            self._ctr[0] = self._count
            self.proc.inbox.end()
            got = self.proc.outbox.read_into(self._out, self._seq)  # once per sample: cheap
            if got is not None:
                self._seq = got
                o = self._out
                if o["n"][0] != self._last_n:
                    self._last_n = float(o["n"][0])
                    self.grad_tau_e = o["grad"].copy()
                    self.score = float(o["score"][0])
                    self.scored = int(self._last_n)

    def _watch(self, t: float) -> None:
        """In the parent, 10 times a second: a failed or silent scorer stops the session."""
        if self.proc.error is not None:
            raise DetectorError(f"the detector process failed: {self.proc.error}")
        now = time.monotonic()
        if self._count < L_S or self._last_n != getattr(self, "_watch_n", -1.0):
            self._watch_n = self._last_n  # scoring starts with the first full window
            self._last_new = now
            return
        limit = SILENT_S if self._last_n > 0 else STARTUP_S
        if now - self._last_new > limit:
            raise DetectorError(f"the detector process gave no score for {limit} s")

    def close(self) -> dict[str, Any] | None:
        return self.proc.close()
