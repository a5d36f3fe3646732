"""Bus load from frame sizes, bit rate and per-device rates; refusal above the limit.

A classical CAN data frame with an 11-bit identifier and n data bytes is, on the wire::

    SOF 1 + id 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + data 8n + CRC 15      = 34 + 8n stuffable bits
    CRC delimiter 1 + ACK 2 + EOF 7 + intermission 3                      = 13 fixed bits

so 47 + 8n bits without stuffing; the transmitter inserts a stuff bit after every five equal bits
of the stuffable part, at most ⌊(34 + 8n − 1)/4⌋ of them. An 8-byte frame therefore takes 111 to
135 bits; at 1 Mbit/s that is 111-135 µs. The load of a bus is Σ frames/s × bits / bit rate.

The check refuses a bus whose **worst-case** (fully stuffed) load exceeds ``can.load_limit``
(0.8 by default): a configuration that only fits on the nominal count fails on the data patterns
that stuff most, and a bus near 100 % delays the lowest-priority frames without bound. The
nominal figure is shown beside it.

Per tick the host sends one MIT command to every device due (a device at ``rate_hz`` below the
control rate is commanded every ``loop.rate_hz / rate_hz`` ticks) and each answers with one reply;
on the sensor node's bus the host also sends the 1-byte SYNC and the node answers with its frames
at their own rates (``sensor_node.dbc``'s cycle times, scaled by ``can.sensor_node.rate_hz``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from exoapp.errors import ConfigError


def frame_bits(n_bytes: int) -> tuple[int, int]:
    """(nominal, worst-case stuffed) length of a standard-id data frame with n data bytes, in
    bits, interframe space included."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"a classical CAN frame has 0-8 data bytes, not {n_bytes}")
    stuffable = 34 + 8 * n_bytes
    return stuffable + 13, stuffable + 13 + (stuffable - 1) // 4


@dataclass(frozen=True)
class Stream:
    """One periodic frame on a bus."""

    name: str  # e.g. "joint 3 command"
    rate_hz: float
    n_bytes: int = 8


@dataclass
class BusLoad:
    bus: str  # "bus1 (virtual exo1)"
    bitrate: int
    streams: list[Stream] = field(default_factory=list)

    @property
    def nominal(self) -> float:
        return sum(s.rate_hz * frame_bits(s.n_bytes)[0] for s in self.streams) / self.bitrate

    @property
    def worst(self) -> float:
        return sum(s.rate_hz * frame_bits(s.n_bytes)[1] for s in self.streams) / self.bitrate

    def frames_per_s(self) -> float:
        return sum(s.rate_hz for s in self.streams)

    def line(self) -> str:
        return (
            f"{self.bus}: {self.frames_per_s():.0f} frames/s at {self.bitrate / 1e6:g} Mbit/s, "
            f"load {100 * self.nominal:.1f} % nominal, {100 * self.worst:.1f} % worst case (stuffed)"
        )


def check_load(loads: list[BusLoad], limit: float) -> None:
    """Raise a ConfigError naming the first bus whose worst-case load exceeds ``limit``."""
    for b in loads:
        if b.worst > limit:
            what = ", ".join(f"{s.name} {s.rate_hz:g} Hz" for s in b.streams)
            raise ConfigError(
                "can",
                f"{b.bus} would carry {100 * b.worst:.0f} % worst-case load "
                f"({100 * b.nominal:.0f} % nominal; limit {100 * limit:.0f} %): {what}",
                hint="assign devices to another bus (can.<device>.bus), lower a device's "
                "can.<device>.rate_hz or raise the bit rate; docs/can.md has the arithmetic",
            )
