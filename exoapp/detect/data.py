"""The detector's training data: healthy transparent-mode sessions in simulation.

The paper trains the detector on healthy subjects' demonstrations collected with the robot in
transparent mode. Here the simulated healthy subject (``[patient] kind = "healthy"``, body mass
drawn in 55-90 kg) drives the transparent robot through

* UE-ADL trials of the right arm (``exoapp.data.ueadl``), training participants only
  (``split_participants`` 8:2:1 by participant; the validation participant's trials go to the
  validation sessions, the test participants' are never used), at 0.5-1.0 × speed;
* synthetic tasks: per-joint sinusoids with random centres, amplitudes and periods, circles and
  lemniscates in the (shoulder flexion, elbow) plane, band-limited ``free`` motion, and holds.

Each session's scenario is written beside it (``DIR/scenarios/<name>.toml``) and ``DIR/manifest.json``
lists the sessions with their split, so a training run names exactly what it saw. Sessions run with
``realtime=False`` (the simulator as fast as it goes: a 40 s session in about 6 s).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MANIFEST = "manifest.json"


@dataclass(frozen=True)
class PlannedSession:
    name: str
    split: str  # "train" | "val"
    scenario: dict[str, Any]
    mode: str = "transparent"  # or "track": the robot guides along the scenario's own sinusoid


def _healthy(rng: np.random.Generator) -> dict[str, Any]:
    return {"kind": "healthy", "body_mass_kg": round(float(rng.uniform(55.0, 90.0)), 1)}


def _stream() -> dict[str, Any]:
    return {"rate_hz": 100.0, "latency_s": 0.02, "noise_deg": 0.2}


def _round(v: np.ndarray) -> list[float]:
    return [round(float(x), 2) for x in v]


def plan_sessions(
    *,
    seed: int = 0,
    duration_s: float = 40.0,
    n_ueadl: int = 14,
    n_synthetic: int = 14,
    n_val: int = 4,
    n_track: int = 0,
) -> list[PlannedSession]:
    """The sessions to generate (deterministic in ``seed``)."""
    from exoapp.data.ueadl import list_trials, split_participants

    rng = np.random.default_rng(seed)
    trials = [t for t in list_trials() if t.side == "R"]
    split = split_participants({t.participant for t in trials})
    out: list[PlannedSession] = []

    def ueadl(trial: Any, split_name: str, i: int) -> PlannedSession:
        rel = f"{trial.participant}/{trial.path.name}"
        sc = {
            "name": f"{split_name}-ueadl-{i:02d}",
            "description": f"healthy subject, transparent mode, UE-ADL {rel}",
            "duration_s": duration_s,
            "patient": _healthy(rng),
            "motion": {
                "kind": "ueadl",
                "file": f"ueadl:{rel}",
                "ramp_s": 2.0,
                "end": "loop",
                "return_s": 1.5,
                "time_scale": round(float(rng.uniform(0.5, 1.0)), 2),
            },
            "stream": _stream(),
        }
        return PlannedSession(str(sc["name"]), split_name, sc)

    train_trials = [t for t in trials if t.participant in split.train]
    val_trials = [t for t in trials if t.participant in split.validation]
    for i, j in enumerate(rng.choice(len(train_trials), size=min(n_ueadl, len(train_trials)), replace=False)):
        out.append(ueadl(train_trials[int(j)], "train", i))
    n_val_ueadl = n_val // 2
    for i, j in enumerate(rng.choice(len(val_trials), size=min(n_val_ueadl, len(val_trials)), replace=False)):
        out.append(ueadl(val_trials[int(j)], "val", i))

    def synthetic(split_name: str, i: int) -> PlannedSession:
        kind = ("sinusoid", "sinusoid", "circle", "lemniscate", "free", "sinusoid", "hold")[i % 7]
        if kind == "sinusoid":
            motion: dict[str, Any] = {
                "kind": "sinusoid",
                "centre_deg": _round(rng.uniform([-30, 15, -10, 30, -10], [0, 50, 10, 70, 10])),
                "amplitude_deg": _round(rng.uniform([0, 5, 0, 5, 0], [10, 25, 10, 25, 10])),
                "period_s": _round(rng.uniform(4.0, 15.0, size=5)),
                "phase_deg": _round(rng.uniform(-180, 180, size=5)),
                "ramp_s": 2.0,
            }
        elif kind in ("circle", "lemniscate"):
            motion = {
                "kind": kind,
                "centre_deg": _round(rng.uniform([-25, 30, -5, 45, -5], [-5, 50, 5, 75, 5])),
                "amplitude_deg": _round(rng.uniform(8.0, 20.0, size=2)),
                "period_s": round(float(rng.uniform(6.0, 14.0)), 2),
                "reverse": bool(rng.integers(2)),
                "ramp_s": 2.0,
            }
        elif kind == "free":
            motion = {"kind": "free", "seed": int(rng.integers(1 << 30)), "bandwidth_hz": 0.3, "ramp_s": 2.0}
        else:
            motion = {
                "kind": "hold",
                "start_deg": _round(rng.uniform([-25, 5, -5, 20, -5], [0, 40, 5, 70, 5])),
            }
        sc = {
            "name": f"{split_name}-{kind}-{i:02d}",
            "description": f"healthy subject, transparent mode, synthetic {kind} task",
            "duration_s": duration_s,
            "patient": _healthy(rng),
            "motion": motion,
            "stream": _stream(),
        }
        return PlannedSession(str(sc["name"]), split_name, sc)

    out += [synthetic("train", i) for i in range(n_synthetic)]
    out += [synthetic("val", i) for i in range(n_val - n_val_ueadl)]

    def track(split_name: str, i: int) -> PlannedSession:
        patient = (
            _healthy(rng) if i % 2 == 0 else {"kind": "mild", "body_mass_kg": _healthy(rng)["body_mass_kg"]}
        )
        amp = rng.uniform([0, 5, 0, 5, 0], [8, 25, 8, 20, 8]) * (i % 5 != 4)  # every fifth: a hold
        motion = {
            "kind": "sinusoid",
            "centre_deg": _round(rng.uniform([-25, 20, -5, 35, -5], [-5, 45, 5, 65, 5])),
            "amplitude_deg": _round(amp),
            "period_s": _round(rng.uniform(6.0, 15.0, size=5)),
            "phase_deg": [0.0] * 5,
            "ramp_s": 2.0,
        }
        sc = {
            "name": f"{split_name}-track-{patient['kind']}-{i:02d}",
            "description": f"{patient['kind']} subject guided along a sinusoid (track mode), no events",
            "duration_s": duration_s,
            "patient": patient,
            "motion": motion,
            "stream": _stream(),
        }
        return PlannedSession(str(sc["name"]), split_name, sc, mode="track")

    n_track_val = n_track // 6
    out += [track("train", i) for i in range(n_track - n_track_val)]
    out += [track("val", i) for i in range(n_track_val)]
    return out


def generate(
    out_dir: Path,
    *,
    seed: int = 0,
    duration_s: float = 40.0,
    n_ueadl: int = 14,
    n_synthetic: int = 14,
    n_val: int = 4,
    n_track: int = 0,
    progress: Callable[[int, int, str], None] | None = None,
) -> Path:
    """Run the planned sessions into ``out_dir`` (transparent mode, --fast) and write the manifest."""
    import tomli_w

    from exoapp.runtime.session import RunOptions, run_session

    out_dir = Path(out_dir)
    plan = plan_sessions(
        seed=seed,
        duration_s=duration_s,
        n_ueadl=n_ueadl,
        n_synthetic=n_synthetic,
        n_val=n_val,
        n_track=n_track,
    )
    (out_dir / "scenarios").mkdir(parents=True, exist_ok=True)
    entries = []
    for i, p in enumerate(plan):
        if progress is not None:
            progress(i, len(plan), p.name)
        sc_path = out_dir / "scenarios" / f"{p.name}.toml"
        sc_path.write_text(tomli_w.dumps(p.scenario))
        mode_options: dict[str, Any] = {}
        if p.mode == "track":
            from exoapp.backends.sim.scenario import load_scenario
            from exoapp.detect.evaluate import track_options

            mode_options = track_options(load_scenario(sc_path))
        session = run_session(
            RunOptions(
                mode=p.mode,
                mode_options=mode_options,
                scenario=sc_path,
                seed=seed * 1000 + i,
                realtime=False,
                sessions_dir=out_dir / "sessions",
                overrides={"recorder": {"rerun": False}},
            )
        )
        entries.append(
            {
                "name": p.name,
                "split": p.split,
                "mode": p.mode,
                "session": str(session.relative_to(out_dir)),
                "scenario": str(sc_path.relative_to(out_dir)),
            }
        )
    if progress is not None:
        progress(len(plan), len(plan), "done")
    manifest = {
        "seed": seed,
        "duration_s": duration_s,
        "modes": sorted({p.mode for p in plan}),
        "sessions": entries,
    }
    (out_dir / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return out_dir / MANIFEST


def read_manifest(data_dir: Path) -> list[tuple[str, Path]]:
    """(split, session folder) of a generated data folder; a folder without a manifest is read as
    sessions, every one of them training data except those whose name starts with 'val'."""
    from exoapp.errors import DataError

    data_dir = Path(data_dir)
    mpath = data_dir / MANIFEST
    if mpath.is_file():
        m = json.loads(mpath.read_text())
        return [(e["split"], data_dir / e["session"]) for e in m["sessions"]]
    sessions = sorted(p.parent for p in data_dir.rglob("summary.json"))
    if not sessions:
        raise DataError(
            f"{data_dir}: no sessions found",
            hint="generate them with `exoapp train detector-data --out DIR`",
        )
    return [("val" if s.name.startswith("val") else "train", s) for s in sessions]
