"""The ``can`` section of ``exoapp bench``: computed bus load per bus, emulated round trip per device.

The round trip is wall time from the host's command leaving ``write()`` to its reply being decoded
in the next ``read()``, against the emulator in lock-step (the emulator steps the simulation in
between, so this is the emulated path's latency, not a real drive's, which answers in about 100 µs
plus the frames' 111-135 µs on the wire at 1 Mbit/s). It runs with the GIL switch interval that
realtime sessions use (``loop.switch_interval_s``). The p99 includes whatever else the machine runs:
on a shared 2-core machine it is scheduler delay, not the protocol.
"""

from __future__ import annotations

from typing import Any


def can_bench(ticks: int = 2000) -> dict[str, Any]:
    import sys

    from exoapp.backends.base import Command, DriveMode
    from exoapp.backends.can.backend import open_can_backend
    from exoapp.backends.can.layout import bus_loads
    from exoapp.config import AppConfig

    cfg = AppConfig()
    loads = bus_loads(cfg)
    cmd = Command(mode=DriveMode.OFF)
    old = sys.getswitchinterval()
    sys.setswitchinterval(cfg.loop.switch_interval_s)
    try:
        with open_can_backend(cfg, emulate=True, lockstep=True) as be:
            for _ in range(ticks):
                be.write(cmd)
                be.read()
            st = be.stats()
    finally:
        sys.setswitchinterval(old)
    return {
        "bus_load": {b.bus.split(" ")[0]: {"nominal": b.nominal, "worst": b.worst} for b in loads},
        "round_trip_s": st["round_trip_s"],
        "missed": st["missed"],
        "ticks": ticks,
        "note": "default layout at 1 kHz; round trip over the emulator in lock-step (wall s, p50/p99), "
        "GIL switch interval as in realtime sessions",
    }
