"""The ``exoapp`` command line. Each command parses, builds options and calls one library function."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from exoapp.errors import ExoappError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Control software for a dual-mode upper-limb rehabilitation exoskeleton.",
)


def _report_incomplete(root: Path) -> None:
    """After a crash, say what the last runs left behind (their files are kept as they are)."""
    from exoapp.sessions.readers import list_sessions

    if not root.is_dir():
        return
    # Before every run: the summaries only, not every part file of every session ever recorded.
    # A running one is not left behind (_report_other_sessions says that one runs).
    for info in list_sessions(root, check_parts=False):
        if info.status not in ("complete", "running"):
            what = f"{info.ticks} ticks" if info.ticks else "no ticks"
            typer.secho(
                f"note: session {info.name} is {info.status} ({what}; {info.problem or 'no summary'});"
                " its files are kept",
                fg=typer.colors.YELLOW,
                err=True,
            )


def _report_other_sessions() -> None:
    """Whether another exoapp session runs on this machine now, whatever its sessions folder."""
    from exoapp.runtime.cpu import other_sessions

    pids = other_sessions()
    if pids:
        typer.secho(
            f"note: another exoapp session is running on this machine (process {', '.join(map(str, pids))}):"
            " sessions at once share its CPUs, and a realtime one beside another misses deadlines",
            fg=typer.colors.YELLOW,
            err=True,
        )


def _fail(e: ExoappError) -> None:
    typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


def _parse_options(items: list[str]) -> dict[str, Any]:
    """--option key=value pairs; values are parsed as TOML scalars (numbers, booleans, strings)."""
    import tomllib

    out: dict[str, Any] = {}
    for it in items:
        if "=" not in it:
            raise ExoappError(f"--option {it!r}: expected key=value")
        k, v = it.split("=", 1)
        try:
            out[k.strip()] = tomllib.loads(f"v = {v}")["v"]
        except tomllib.TOMLDecodeError:
            out[k.strip()] = v
    return out


@app.command()
def run(
    mode: Annotated[str, typer.Option(help="training mode (see `exoapp modes`)")] = "hold",
    backend: Annotated[str, typer.Option(help="sim (PyBullet) or can")] = "sim",
    duration: Annotated[
        float | None,
        typer.Option(help="session length in seconds, safe stop included (default: the scenario's)"),
    ] = None,
    seed: Annotated[int, typer.Option(help="random seed (sensor noise, patient, stream)")] = 0,
    scenario: Annotated[Path | None, typer.Option(help="scenario TOML (docs/scenarios.md)")] = None,
    realtime: Annotated[
        bool, typer.Option("--realtime/--fast", help="wall-clock 1 kHz, or simulation as fast as it goes")
    ] = False,
    sessions: Annotated[Path, typer.Option(help="folder for session recordings")] = Path("sessions"),
    gui: Annotated[bool, typer.Option(help="open the PyBullet GUI")] = False,
    config: Annotated[Path | None, typer.Option(help="config TOML (docs/config.md)")] = None,
    friction: Annotated[
        Path | None, typer.Option(help="friction calibration TOML from `exoapp calibrate friction`")
    ] = None,
    option: Annotated[list[str] | None, typer.Option(help="mode option key=value (repeatable)")] = None,
    patient: Annotated[
        str | None, typer.Option(help="--mode passive: patient profile ID to continue (exoapp patients)")
    ] = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
    can_interface: Annotated[
        str | None,
        typer.Option(help="--backend can: python-can interface of every bus (socketcan, pcan, virtual ...)"),
    ] = None,
    can_channel: Annotated[
        str | None,
        typer.Option(help="--backend can: channel per bus in use, comma-separated (can0,can1,can2)"),
    ] = None,
    emulate: Annotated[
        bool, typer.Option(help="--backend can: run the PyBullet device emulators on the virtual interface")
    ] = False,
    yes: Annotated[
        bool,
        typer.Option("--yes", "--confirm-enable", help="--backend can: enable the motors without asking"),
    ] = False,
) -> None:
    """Run a training session and record it under SESSIONS/<timestamp>-<mode>/."""
    from exoapp.commands import session_bars
    from exoapp.runtime.session import RunOptions, run_session

    _report_incomplete(sessions)
    _report_other_sessions()
    try:
        opts = RunOptions(
            mode=mode,
            backend=backend,
            duration_s=duration,
            seed=seed,
            scenario=scenario,
            realtime=realtime,
            sessions_dir=sessions,
            gui=gui,
            config=config,
            mode_options={**_parse_options(option or []), **({"patient": patient} if patient else {})},
            overrides={"controller": {"friction_file": str(friction)}} if friction else {},
            can_interface=can_interface,
            can_channel=can_channel,
            emulate=emulate,
            confirm_enable=yes,
        )
        label = f"{mode} ({'realtime' if realtime else 'fast'})"
        with session_bars(quiet) as bar:
            path = run_session(opts, progress=(lambda t, total: bar(label, t, total)) if bar else None)
    except ExoappError as e:
        _fail(e)
        return
    from exoapp.sessions.readers import read_summary

    s = read_summary(path)
    typer.echo(f"session: {path}")
    typer.echo("  " + summary_line(s))
    for note in (ending_note(s), timing_note(s)):
        if note:
            typer.echo("  " + note)
    if s.get("cpu_share"):
        from exoapp.runtime.cpu import describe

        typer.echo("  " + describe(s["cpu_share"]))
    if s.get("safety_events"):
        typer.echo(f"  safety events: {len(s['safety_events'])} (see events.jsonl)")
    if set(s.get("events_by_kind") or {}) & WARNING_EVENTS:
        from exoapp.sessions.readers import read_events

        for ev in read_events(path):
            if ev["kind"] in WARNING_EVENTS:
                hint = f" ({ev['hint']})" if ev.get("hint") else ""
                typer.echo(f"  warning: {ev['message']}{hint}")
    typer.echo(f"  view it: exoapp view {path}")
    typer.echo(f"  report:  exoapp report {path}")


# Events that mean the session did not run as configured, or on what it was not meant for: the run
# command repeats them under its summary, since few read events.jsonl after every session.
WARNING_EVENTS = frozenset(
    {
        "detector.untrained_mode",  # the detector scored a mode it was not trained on
        "loop.priority_unavailable",  # a realtime control thread without SCHED_FIFO
        "loop.cpu_latency_unavailable",  # idle CPUs may halt: later wake-ups
        "loop.worker_slow_start",  # the loop ticked before a worker thread's first call
    }
)


def ending_note(s: dict[str, Any]) -> str | None:
    """Why a session ended before its planned end (a safety stop, an operator's), or None when it
    ran to its end. The summary line's tick count alone does not say that it was cut short."""
    by = s.get("stopped_by")
    if not by or by == "end of session":
        return None
    planned = s.get("planned_duration_s")
    of = f" of {_fmt(planned)} s" if planned is not None else ""
    return f"ended early, after {_fmt(s.get('duration_s'))} s{of}: {by}"


def timing_note(s: dict[str, Any]) -> str | None:
    """For a realtime session that missed deadlines, what the machine did meanwhile: the share of its
    CPU time the hypervisor took, and how long the control thread waited for a CPU. Either can
    stall the loop, and the engineer should know which before blaming the code."""
    missed = (s.get("loop") or {}).get("missed") or 0
    if s.get("clock") != "realtime" or missed == 0:
        return None
    from exoapp.runtime.clock import steal_share

    seen = []
    if (share := steal_share(s.get("machine_steal_s"), s.get("wall_s") or 0.0)) is not None:
        seen.append(f"the hypervisor took {share:.2%} of this machine's CPU time")
    if (wait_s := s.get("control_run_delay_s")) is not None:
        seen.append(f"the control thread waited {wait_s * 1e3:.1f} ms in all for a CPU")
    meanwhile = f" (meanwhile {' and '.join(seen)})" if seen else ""
    return f"missed {missed} deadlines{meanwhile}: `exoapp doctor` says what bounds this machine's timing"


def _fmt(x: Any, scale: float = 1.0, spec: str = ".2f") -> str:
    return "n/a" if x is None else format(x * scale, spec)


def summary_line(s: dict[str, Any]) -> str:
    """The key figures of a summary.json in one line (missing figures read n/a): the loop's
    lateness for a realtime session; for a --fast one, which has no deadlines in simulated time,
    how much faster than real time it ran."""
    loop = s.get("loop") or {}
    rmse = s.get("tracking_rmse_deg") or []
    if s.get("clock") == "fast":
        timing = f"fast, {_fmt(s.get('realtime_factor'), spec='.1f')}x real time"
    else:
        late = _fmt(loop.get("late_p99_s"), 1e6, ".0f")
        timing = f"lateness p99 {late} us, missed {loop.get('missed')}"
    return (
        f"{s.get('ticks')} ticks, {_fmt(s.get('duration_s'))} s; {timing}; "
        f"tracking RMSE (deg) {', '.join(_fmt(x) for x in rmse) or 'n/a'}"
    )


@app.command("config")
def config_cmd(
    file: Annotated[Path | None, typer.Argument(help="a config TOML to check and resolve")] = None,
    reference: Annotated[bool, typer.Option("--reference", help="print the reference (Markdown)")] = False,
) -> None:
    """Check a config file and print it resolved (with every default), or print the reference."""
    import tomli_w

    from exoapp.config import load_config, reference_markdown, to_dict

    if reference:
        typer.echo(reference_markdown(), nl=False)
        return
    try:
        cfg = load_config(file)
    except ExoappError as e:
        _fail(e)
        return
    typer.echo(tomli_w.dumps(to_dict(cfg)), nl=False)


@app.command()
def bench(
    as_json: Annotated[bool, typer.Option("--json", help="print the results as JSON")] = False,
    duration: Annotated[float, typer.Option(help="seconds of the realtime loop and each bare loop")] = 60.0,
    memory_duration: Annotated[float, typer.Option(help="seconds of the --fast memory session")] = 600.0,
    fast_duration: Annotated[
        float, typer.Option(help="simulated seconds of each --fast real-time-factor session")
    ] = 20.0,
    mode: Annotated[
        str, typer.Option(help="mode of the control-loop measurement (mirror: with the models)")
    ] = "mirror",
    history: Annotated[Path, typer.Option(help="history file (JSON lines)")] = Path(
        "sessions/bench-history.jsonl"
    ),
    trace_cpu_wait: Annotated[
        bool,
        typer.Option(
            "--trace-cpu-wait",
            help="for each missed deadline of both loops, record how long the thread waited for a CPU "
            "(a schedstat read per tick: a diagnostic run, not the reference one)",
        ),
    ] = False,
) -> None:
    """Measure real-time performance against the bare machine (docs/runtime.md)."""
    from exoapp.bench import append_history, run_bench, table

    def say(msg: str) -> None:
        typer.echo(f"bench: {msg}", err=True)

    result = run_bench(
        duration, memory_duration, mode, progress=say, trace_cpu_wait=trace_cpu_wait, fast_s=fast_duration
    )
    prev = append_history(result, history)
    typer.echo(json.dumps(result, indent=2) if as_json else table(result, prev), nl=not as_json)


@app.command()
def doctor(
    sessions: Annotated[Path, typer.Option(help="the sessions folder to check")] = Path("sessions"),
) -> None:
    """Check this machine: libraries, weights, robot model, dataset, disk, real-time priority, kernel
    preemption, the hypervisor's share of the CPUs, CAN."""
    from exoapp.doctor import FAIL, OK, run

    root = Path(__file__).resolve().parents[1]
    checks = run(root, sessions)
    for c in checks:
        colour = {OK: typer.colors.GREEN, FAIL: typer.colors.RED}.get(c.status, typer.colors.YELLOW)
        typer.secho(f"{c.status:>4}  {c.name:<28} {c.detail}", fg=colour)
        if c.fix and c.status != OK:
            typer.echo(f"      {'':<28} fix: {c.fix}")
    bad = [c for c in checks if c.status == FAIL]
    warned = sum(c.status != OK for c in checks) - len(bad)
    typer.echo(f"{len(checks)} checks: {len(bad)} failed, {warned} warnings")
    if bad:
        raise typer.Exit(1)


@app.command()
def faults(
    as_json: Annotated[bool, typer.Option("--json", help="print the results as JSON")] = False,
    write: Annotated[Path | None, typer.Option(help="write the Markdown table here (docs/faults.md)")] = None,
    only: Annotated[list[str] | None, typer.Option(help="run only this case (repeatable)")] = None,
    backend: Annotated[
        str, typer.Option(help="sim, can (emulated, docs/can.md) or all: each case where it makes sense")
    ] = "all",
) -> None:
    """Run the fault-injection suite: every fault on a real session, in simulation and over emulated
    CAN; time to a safe state, worst range excursion, files complete (exoapp/reliability.py)."""
    from exoapp.reliability import CASES, markdown, run_all, runs

    try:
        runs(backend)
        unknown = sorted(set(only or []) - {c.name for c in CASES})
        if unknown:
            raise ExoappError(
                f"--only {unknown[0]!r}: no such fault case",
                hint="the cases are the rows of docs/faults.md, e.g. --only 'sensor NaN'",
            )
    except ExoappError as e:
        _fail(e)
        return
    results = run_all(only=only, backend=backend, progress=lambda m: typer.echo(f"faults: {m}", err=True))
    cmd = "exoapp faults --write docs/faults.md" + ("" if backend == "all" else f" --backend {backend}")
    if write is not None:
        from exoapp.sessions.atomic import atomic_write_bytes

        atomic_write_bytes(write, markdown(results, cmd).encode("utf-8"))
    if as_json:
        typer.echo(json.dumps(results, indent=2, default=str))
    else:
        typer.echo(markdown(results, cmd))
    if any(r.get("passed") is False for r in results):
        raise typer.Exit(1)


@app.command()
def modes() -> None:
    """List the training modes found through the `exoapp.modes` entry points."""
    from exoapp.modes.registry import discover

    infos = discover()
    if not infos:
        typer.echo("no modes installed")
    for m in infos:
        if m.error:
            typer.secho(
                f"  {m.name:<14} BROKEN  {m.target} ({m.distribution}): {m.error}", fg=typer.colors.RED
            )
        else:
            typer.echo(f"  {m.name:<14} {m.summary}  [{m.target}, {m.distribution}]")


@app.command("sessions")
def sessions_cmd(
    root: Annotated[Path, typer.Argument(help="sessions folder")] = Path("sessions"),
    as_json: Annotated[bool, typer.Option("--json", help="machine-readable output")] = False,
) -> None:
    """List recorded sessions with their key figures."""
    from exoapp.sessions.readers import list_sessions

    items = list_sessions(root)
    if as_json:
        typer.echo(json.dumps([i.as_dict() for i in items], indent=2))
        return
    if not items:
        typer.echo(f"no sessions in {root}")
    for i in items:
        typer.echo(i.line())


@app.command()
def compare(
    a: Annotated[Path, typer.Argument(help="a session folder")],
    b: Annotated[Path, typer.Argument(help="the session folder to compare it with")],
    timing: Annotated[
        bool, typer.Option("--timing", help="also compare the wall-clock columns (lateness, tick time)")
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="machine-readable output")] = False,
) -> None:
    """Compare two sessions' recorded signals and events, column by column (exit 1 if they differ).

    The same --fast command at two commits records identical signals unless the change reached
    what the robot does: run it before and after a refactor, and compare.
    """
    from exoapp.sessions.compare import compare_sessions

    try:
        result = compare_sessions(a, b, timing=timing)
    except ExoappError as e:
        _fail(e)
        return
    if as_json:
        typer.echo(json.dumps(result.as_dict(), indent=2))
    else:
        for line in result.lines():
            typer.echo(line)
    if not result.identical:
        raise typer.Exit(1)


@app.command()
def view(
    session: Annotated[Path, typer.Argument(help="a session folder")],
    layout: Annotated[bool, typer.Option(help="print the viewer's layout (views and tabs) instead")] = False,
) -> None:
    """Open a session's recording.rrd in the Rerun viewer (or print the command that does)."""
    rrd = session / "recording.rrd" if session.is_dir() else session
    if not rrd.exists():
        _fail(ExoappError(f"{rrd}: no recording", hint="is this a session folder?"))
    if layout:
        from exoapp.report.view import blueprint_views

        try:
            views, containers = blueprint_views(rrd)
        except ExoappError as e:
            _fail(e)
            return
        for v in views:
            typer.echo(f"{v.kind:<11} {v.name:<28} {v.origin}")
        typer.echo(f"groups: {', '.join(containers)}")
        return
    viewer = shutil.which("rerun")
    cmd = [viewer or "rerun", str(rrd)]
    if viewer is None or not sys.stdout.isatty():
        typer.echo(" ".join(cmd))
        return
    import subprocess

    subprocess.Popen(cmd)
    typer.echo(f"opened {rrd} in the Rerun viewer")


import exoapp.commands.detector  # noqa: E402
import exoapp.commands.passive  # noqa: E402

# Model commands register themselves on train_app / eval_app when their module is imported.
# (one import per model module below)
import exoapp.commands.predictor  # noqa: E402, F401
from exoapp.commands.calibrate import calibrate_app  # noqa: E402
from exoapp.commands.can import can_app  # noqa: E402
from exoapp.commands.evaluate import eval_app  # noqa: E402
from exoapp.commands.train import train_app  # noqa: E402

app.add_typer(calibrate_app, name="calibrate")
app.add_typer(eval_app, name="eval")
app.add_typer(train_app, name="train")
app.add_typer(can_app, name="can")
from exoapp.commands.report import patients_app, report_cmd  # noqa: E402

app.add_typer(patients_app, name="patients")
app.command("report")(report_cmd)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
