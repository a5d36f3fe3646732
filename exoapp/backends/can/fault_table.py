"""The CAN fault cases, each run as a real emulated session, and the table of docs/can.md.

``python -m exoapp.backends.can.fault_table`` runs every case (about 4 s each) and prints the
Markdown table: the time from the injection to the stop request and to the compliant hold, the
worst excursion past the session's range, and whether every session file is there and readable
(signals, events, summary, recording, the CAN log read back with python-can).
"""

from __future__ import annotations

import math
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from exoapp.backends.can.emulator import CanFault

TRACK = {"amplitude_deg": [15.0, 15.0, 15.0, 20.0, 15.0], "period_s": 6.0, "ramp_s": 1.0}
T_FAULT_S = 1.0  # emulator time of every injection
CASES: dict[str, CanFault] = {
    "dropped replies (joint 3)": CanFault("drop", T_FAULT_S, device="joint3"),
    "drive error code 2 (joint 4)": CanFault("error_code", T_FAULT_S, device="joint4", value=2),
    "bus-off (bus 0: joints 1-2)": CanFault("bus_off", T_FAULT_S, device="joint1"),
    "stale sensor (node frames frozen)": CanFault("freeze", T_FAULT_S, device="sensor_node"),
    "over-temperature 95 °C (joint 5)": CanFault("overtemp", T_FAULT_S, device="joint5", value=95),
    "corrupted reply (joint 4, one frame)": CanFault(
        "corrupt", T_FAULT_S, device="joint4", end_s=T_FAULT_S + 1.5e-3
    ),
    "delayed replies, 5 ticks (joint 3)": CanFault("delay", T_FAULT_S, device="joint3", value=5),
    "emulator thread raises": CanFault("crash", T_FAULT_S, device="sensor_node"),
}


@dataclass
class FaultResult:
    case: str
    session: Path
    to_stop_request_s: float  # injection -> safety stop request (backend fault)
    to_hold_s: float  # injection -> compliant hold reached
    worst_excursion_deg: float  # largest q beyond the session range, any joint (0: none)
    files_complete: bool
    cause: str  # the fault's first message

    def row(self) -> str:
        return (
            f"| {self.case} | {1e3 * self.to_stop_request_s:.0f} ms | {self.to_hold_s:.3f} s | "
            f"{self.worst_excursion_deg:.2f}° | {'yes' if self.files_complete else 'NO'} | {self.cause} |"
        )


def files_complete(path: Path) -> bool:
    """Every session file is there and reads back (the CAN log with python-can)."""
    import can

    from exoapp.sessions import readers

    try:
        s = readers.read_summary(path)
        readers.read_events(path)
        sig = readers.signals_numpy(path, ["tick"])
        frames = sum(1 for _ in can.BLFReader(str(path / "can.blf")))
    except Exception:  # any unreadable file is the answer "no", whatever raised
        return False
    ok = s.get("status") == "complete" and (path / "recording.rrd").exists() and (path / "can.json").exists()
    return bool(ok and frames > 0 and np.array_equal(sig["tick"], np.arange(len(sig["tick"]))))


def run_case(name: str, fault: CanFault, root: Path, duration_s: float = 4.0) -> FaultResult:
    from exoapp.runtime.session import RunOptions, run_session
    from exoapp.sessions import readers

    path = run_session(
        RunOptions(
            mode="track",
            backend="can",
            duration_s=duration_s,
            scenario=Path("no-patient"),
            sessions_dir=root,
            mode_options=dict(TRACK),
            emulate=True,
            confirm_enable=True,
            can_faults=[fault],
        )
    )
    events = readers.read_events(path)
    # The loop's t runs one tick behind the emulator's (the host's startup exchange).
    t_inj = fault.start_s - 1e-3
    stop = next((e for e in events if e["kind"] == "safety.backend_fault"), None)
    hold = next((e for e in events if e["kind"] == "safety.stopped"), None)
    cfg = readers.read_config(path)["robot"]
    lo, hi = np.radians(cfg["q_min_deg"]), np.radians(cfg["q_max_deg"])
    sig = readers.signals_numpy(path, [f"q_{i}" for i in range(1, 6)])
    q = np.stack([sig[f"q_{i}"] for i in range(1, 6)], axis=1)
    beyond = np.maximum(q - hi, lo - q).max(initial=-math.inf)
    return FaultResult(
        case=name,
        session=path,
        to_stop_request_s=(stop["t"] - t_inj) if stop else math.inf,
        to_hold_s=(hold["t"] - t_inj) if hold else math.inf,
        worst_excursion_deg=max(0.0, math.degrees(float(beyond))),
        files_complete=files_complete(path),
        cause=(stop["message"].removeprefix("backend fault: ") if stop else "no stop"),
    )


def table(results: list[FaultResult]) -> str:
    head = [
        "| fault (injected at t = 1 s) | to stop request | to compliant hold | worst range excursion "
        "| files complete | cause logged |",
        "|---|---|---|---|---|---|",
    ]
    return "\n".join(head + [r.row() for r in results])


def main(argv: list[str] | None = None) -> int:
    root = Path(tempfile.mkdtemp(prefix="exoapp-can-faults-"))
    results = []
    for name, f in CASES.items():
        print(f"running: {name}", file=sys.stderr)
        results.append(run_case(name, f, root))
    print(table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
