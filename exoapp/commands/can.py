"""``exoapp can check`` and ``exoapp can load``: commissioning of the CAN buses (docs/can.md)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import typer

from exoapp.commands import fail
from exoapp.errors import ExoappError

can_app = typer.Typer(no_args_is_help=True, help="CAN buses: bus load, devices, zeroing (docs/can.md).")

ConfigOpt = Annotated[Path | None, typer.Option(help="config TOML (docs/config.md), its [can] table")]
InterfaceOpt = Annotated[str | None, typer.Option(help="python-can interface of every bus")]
ChannelOpt = Annotated[str | None, typer.Option(help="channel per bus in use, comma-separated")]


def _cfg(config: Path | None, interface: str | None, channel: str | None, emulate: bool) -> Any:
    from exoapp.backends.can.session import apply_options
    from exoapp.config import load_config

    return apply_options(load_config(config), interface, channel, emulate, confirm=False)


def load_report(cfg: Any) -> dict[str, Any]:
    """Computed load of every bus in use, and whether the startup check accepts it."""
    from exoapp.backends.can.layout import bus_loads, resolve
    from exoapp.backends.can.load import frame_bits

    loads = bus_loads(cfg)
    _, devices, _ = resolve(cfg)
    limit = cfg.can.load_limit
    return {
        "frame_bits_8_bytes": frame_bits(8),
        "limit": limit,
        "buses": [
            {
                "bus": b.bus,
                "bitrate": b.bitrate,
                "frames_per_s": b.frames_per_s(),
                "nominal": b.nominal,
                "worst": b.worst,
                "accepted": b.worst <= limit,
                "streams": [{"name": s.name, "rate_hz": s.rate_hz, "bytes": s.n_bytes} for s in b.streams],
            }
            for b in loads
        ],
        "devices": [
            {"device": d.name, "bus": d.bus, "id": d.can_id, "rate_hz": cfg.loop.rate_hz / d.every}
            for d in devices
        ],
    }


@can_app.command("load")
def load_cmd(
    config: ConfigOpt = None,
    interface: InterfaceOpt = None,
    channel: ChannelOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
) -> None:
    """Show the computed load of every bus (frame sizes, bit rate, per-device rates)."""
    try:
        cfg = _cfg(config, interface, channel, emulate=False)
        rep = load_report(cfg)
    except ExoappError as e:
        fail(e)
        return
    if as_json:
        typer.echo(json.dumps(rep, indent=2))
        return
    nom, worst = rep["frame_bits_8_bytes"]
    typer.echo(f"an 8-byte standard frame is {nom} bits nominal, {worst} bits fully stuffed")
    for b in rep["buses"]:
        verdict = "ok" if b["accepted"] else f"REFUSED (over {100 * rep['limit']:.0f} %)"
        typer.echo(
            f"{b['bus']}: {b['frames_per_s']:.0f} frames/s at {b['bitrate'] / 1e6:g} Mbit/s: "
            f"{100 * b['nominal']:.1f} % nominal, {100 * b['worst']:.1f} % worst case  {verdict}"
        )
        for s in b["streams"]:
            typer.echo(f"    {s['name']:<28} {s['rate_hz']:>7.0f} Hz  {s['bytes']} bytes")
    if not all(b["accepted"] for b in rep["buses"]):
        raise typer.Exit(2)


@can_app.command("check")
def check_cmd(
    config: ConfigOpt = None,
    interface: InterfaceOpt = None,
    channel: ChannelOpt = None,
    emulate: Annotated[
        bool, typer.Option(help="check against the emulator on the virtual interface")
    ] = False,
    zero: Annotated[
        bool, typer.Option(help="lead through zeroing each drive, one confirmation each")
    ] = False,
    yes: Annotated[bool, typer.Option("--yes", help="answer yes to every confirmation (CI)")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
) -> None:
    """List the devices found with their temperatures and errors; optionally zero the drives."""
    from exoapp.backends.base import Command, DriveMode
    from exoapp.backends.can.backend import open_can_backend
    from exoapp.backends.sim.scenario import default_scenario

    try:
        cfg = _cfg(config, interface, channel, emulate)
        sc = default_scenario()
        be = open_can_backend(
            cfg, emulate=cfg.can.emulate, lockstep=cfg.can.emulate, q0=sc.start_pose(), require_all=False
        )
    except ExoappError as e:
        fail(e)
        return
    out: dict[str, Any] = {"bus_load": load_report(cfg)["buses"], "zeroed": []}
    with be:
        devices = be.devices_report()
        out["devices"] = devices
        if not as_json:
            for b in out["bus_load"]:
                typer.echo(
                    f"{b['bus']}: load {100 * b['nominal']:.1f} % nominal, {100 * b['worst']:.1f} % worst"
                )
            typer.echo(f"{'device':<30}{'bus':>4}{'id':>6}{'rate Hz':>9}  {'answer':<7}{'temp °C':>8}  error")
            for d in devices:
                temp = d.get("temperature_C", math.nan)
                typer.echo(
                    f"{d['device']:<30}{d['bus']:>4}{d['id']:>6}{d['rate_hz']:>9.0f}  "
                    f"{'yes' if d['answered'] else 'NO':<7}{'' if math.isnan(temp) else f'{temp:.0f}':>8}  "
                    f"{d.get('error', '')}"
                )
        missing = [d["device"] for d in devices if not d["answered"]]
        if missing:
            fail(
                ExoappError(
                    f"no answer from {', '.join(missing)}", hint="check power, wiring, termination, ids"
                )
            )
        if zero:
            for dev in be.actuators:
                q = f"Move joint {dev.joint} to its zero pose and hold it there. Set {dev.name}'s zero now?"
                if not (yes or typer.confirm(q, default=False, err=True)):
                    typer.echo(f"  {dev.name}: skipped")
                    continue
                be.zero(dev.key)
                be.write(Command(mode=DriveMode.OFF))
                s = be.read()
                p = s.q[dev.joint - 1] if dev.kind == "module" else s.theta[dev.joint - 3]
                out["zeroed"].append({"device": dev.name, "position_after_rad": float(p)})
                if not as_json:
                    typer.echo(f"  {dev.name}: zero set; it now reads {math.degrees(float(p)):.2f} deg")
    if as_json:
        typer.echo(json.dumps(out, indent=2))
