"""``--backend can`` inside :func:`exoapp.runtime.session.run_session`: options, emulator, confirmation.

The command-line options override the config (``--can-interface`` every bus's interface,
``--can-channel`` a comma-separated channel per bus in use, ``--emulate`` ``can.emulate``, ``--yes``
``can.enable_without_prompt``), so ``exoapp calibrate friction`` and ``exoapp eval tracking`` reach
the same path through ``--config`` with a ``[can]`` table and need no options of their own.

The motors are never enabled until the operator confirms: on a terminal the session asks, after
the devices have answered and before the session folder exists; without a terminal it refuses
unless ``--yes`` (or ``can.enable_without_prompt``) says so.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Any

import numpy as np

from exoapp.backends.base import Backend
from exoapp.backends.can.backend import CanBackend, open_can_backend
from exoapp.config import AppConfig
from exoapp.errors import BackendError


def apply_options(
    cfg: AppConfig, interface: str | None, channel: str | None, emulate: bool, confirm: bool
) -> AppConfig:
    """The config with the command line's CAN options applied."""
    c = cfg.can
    if interface:
        for i in range(3):
            b = getattr(c, f"bus{i}")
            c = dataclasses.replace(c, **{f"bus{i}": dataclasses.replace(b, interface=interface)})
    if channel:
        from exoapp.backends.can.layout import resolve

        used = sorted({d.bus for d in resolve(dataclasses.replace(cfg, can=c))[1]})
        names = [x.strip() for x in channel.split(",")]
        if len(names) != len(used):
            raise BackendError(
                f"--can-channel {channel!r}: {len(names)} channel(s) for {len(used)} buses in use "
                f"(bus{', bus'.join(map(str, used))})",
                hint="give one channel per bus, comma-separated, e.g. can0,can1,can2",
            )
        for i, name in zip(used, names, strict=True):
            b = getattr(c, f"bus{i}")
            c = dataclasses.replace(c, **{f"bus{i}": dataclasses.replace(b, channel=name)})
    if emulate:
        c = dataclasses.replace(c, emulate=True)
    if confirm:
        c = dataclasses.replace(c, enable_without_prompt=True)
    return dataclasses.replace(cfg, can=c)


def confirm_enable(backend: CanBackend, ask: Any = None) -> None:
    """Ask the operator before the drives may be enabled; refuse without an answer."""
    if backend.cfg.can.enable_without_prompt:
        return
    names = ", ".join(d.name for d in backend.actuators)
    if ask is None:
        if not sys.stdin.isatty():
            raise BackendError(
                "the motors are not enabled without the operator's confirmation",
                hint="run on a terminal and answer the prompt, or pass --yes (CI with --emulate)",
            )
        import typer

        def ask(text: str) -> bool:
            return bool(typer.confirm(text, default=False, err=True))

    if not ask(f"All devices answered. Enable {names}? The arm will be under motor torque."):
        raise BackendError("the operator did not confirm: the motors stay disabled")


def open_for_session(opts: Any, cfg: AppConfig, scenario: Any, seed: int, q0: np.ndarray) -> Backend:
    from exoapp.backends.faults import FaultyBackend

    cfg = apply_options(cfg, opts.can_interface, opts.can_channel, opts.emulate, opts.confirm_enable)
    world = scenario.make_world(cfg, np.random.default_rng(seed + 1)) if cfg.can.emulate else None
    if not cfg.can.emulate and not opts.realtime:
        raise BackendError(
            "--fast runs only against the emulator", hint="use --realtime on the robot, or add --emulate"
        )
    backend = open_can_backend(
        cfg,
        emulate=cfg.can.emulate,
        lockstep=not opts.realtime,
        world=world,
        q0=q0,
        seed=seed,
        faults=list(opts.can_faults),
    )
    try:
        confirm_enable(backend)
    except BaseException:
        backend.close()
        raise
    if opts.faults:
        wrapped = FaultyBackend(backend, opts.faults)
        wrapped.attach_session = backend.attach_session  # type: ignore[attr-defined]
        return wrapped
    return backend
