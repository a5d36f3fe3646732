"""Session reports and patient progress (docs/reports.md): what the therapist sees.

The browser test renders a report in headless Chromium (Debian's ``chromium``). It is skipped
where Chromium is absent, except under CI (``CI=true``), where a missing browser is a failure:
the README's test command installs it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from exoapp.cli import app
from exoapp.errors import DataError, ExoappError
from exoapp.promp.profile import PatientProfile, add_clinical_score
from exoapp.report.progress import build_progress_report
from exoapp.report.session import build_session_report
from exoapp.sessions import readers

runner = CliRunner()


def _run(tmp: Path, mode: str, scenario: str, duration: float, **kw: Any) -> Path:
    from exoapp.runtime.session import RunOptions, run_session

    return run_session(
        RunOptions(
            mode=mode,
            scenario=scenario,  # type: ignore[arg-type]
            duration_s=duration,
            seed=0,
            sessions_dir=tmp,
            overrides={"recorder": {"rerun": False}, **kw.pop("overrides", {})},
            **kw,
        )
    )


@pytest.fixture(scope="module")
def conflict_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tracking session with the conflict scenario's tremor and deviation events labelled."""
    return _run(tmp_path_factory.mktemp("conflict"), "track", "conflict", 26.0)


def _needs_data() -> None:
    from exoapp.data.ueadl import dataset_root

    try:
        dataset_root()
    except DataError as e:
        pytest.skip(f"UE-ADL dataset absent: {e}")


def test_summary_states_the_range_reached_while_in_control(conflict_session: Path) -> None:
    s = readers.read_summary(conflict_session)
    sig = readers.signals_numpy(conflict_session, ["q_1", "q_2", "q_3", "q_4", "q_5", "safety_state"])
    ok = sig["safety_state"] <= 1
    assert 0 < ok.sum() < len(ok)  # the end-of-session stop is left out
    for j in range(5):
        q = np.degrees(sig[f"q_{j + 1}"][ok])
        assert s["rom_reached_deg"]["min"][j] == pytest.approx(q.min(), abs=1e-9)
        assert s["rom_reached_deg"]["max"][j] == pytest.approx(q.max(), abs=1e-9)
    assert s["rom_limits_deg"]["min"] == pytest.approx([-90, -45, -30, -5, -30])
    assert s["w_mean"] == pytest.approx(2.0)  # no detector: w(0) with the paper's λ, χ


def test_session_report_states_the_summary_and_draws_every_figure(
    conflict_session: Path, tmp_path: Path
) -> None:
    from matplotlib.image import imread

    rep = build_session_report(conflict_session, tmp_path / "r")
    s = readers.read_summary(conflict_session)
    assert rep.figures == ["rom.png", "joints.png", "torque.png", "anomaly.png", "safety.png"]
    html = rep.path.read_text()
    for f in rep.figures:
        img = imread(tmp_path / "r" / f)
        assert img.shape[0] > 150 and img.shape[1] > 500
        assert img[..., :3].std() > 0.05  # not a blank canvas
        assert f'src="{f}"' in html
    assert "<script" not in html and "http" not in html.split("</style>")[1]  # offline, no script
    key = json.loads((tmp_path / "r" / "report.json").read_text())["key"]
    assert key["tracking_rmse_deg"] == s["tracking_rmse_deg"]
    assert key["rom_reached_deg"] == s["rom_reached_deg"]
    assert key["safety_events"] == len(s["safety_events"])
    # The key table shows the summary's numbers, rounded as printed.
    table = html.split('id="key-figures"')[1].split("</table>")[0]
    assert ", ".join(f"{v:.2f}" for v in s["tracking_rmse_deg"]) in table
    assert ", ".join(f"{v:.2f}" for v in s["tau_e_rms_Nm"]) in table


def test_a_rebuilt_report_replaces_the_old_one_whole(conflict_session: Path, tmp_path: Path) -> None:
    out = tmp_path / "r"
    build_session_report(conflict_session, out)
    (out / "stale.png").write_bytes(b"old")
    build_session_report(conflict_session, out)
    assert not (out / "stale.png").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["r"]  # no temporary folder left


def test_report_of_a_damaged_or_unclosed_session_is_one_clear_line(
    conflict_session: Path, tmp_path: Path
) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(conflict_session, broken)
    (broken / "summary.json").unlink()
    r = runner.invoke(app, ["report", str(broken)])
    assert r.exit_code == 2
    assert "did not close" in r.output and "Traceback" not in r.output
    assert not (broken / "report").exists()
    (broken / "summary.json").write_text("{not json")
    r = runner.invoke(app, ["report", str(broken)])
    assert r.exit_code == 2 and "unreadable" in r.output
    assert sorted(p.name for p in broken.iterdir()) == sorted(p.name for p in conflict_session.iterdir())
    r = runner.invoke(app, ["report"])
    assert r.exit_code == 2 and "give a session folder or --patient" in r.output


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed; the README's test command installs it")
        pytest.skip("chromium is not installed (apt-get install chromium)")
    return exe


# Prepended to a copy of the report for the test: records every error event (a failed image
# counts) and console message, and on load, which figures decoded. The report itself has no script.
HARNESS = """<script>
window.__errors = [];
window.addEventListener('error', e => window.__errors.push(String(e.message || (e.target && e.target.src))), true);
for (const k of ['error', 'warn']) { const f = console[k]; console[k] = (...a) => { window.__errors.push(k + ': ' + a.join(' ')); f.apply(console, a); }; }
window.addEventListener('load', () => {
  const imgs = [...document.images];
  document.documentElement.setAttribute('data-figures', imgs.map(i => i.getAttribute('src') + ':' + (i.complete && i.naturalWidth > 0 ? 'ok' : 'broken')).join(' '));
  document.documentElement.setAttribute('data-errors', JSON.stringify(window.__errors));
});
</script>"""  # noqa: E501


def _render(exe: str, page: Path, shot: Path) -> tuple[str, str]:
    flags = [
        exe,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--enable-logging=stderr",
        "--v=0",
        "--virtual-time-budget=5000",
        "--window-size=1200,2400",
    ]
    url = page.resolve().as_uri()
    dom = subprocess.run([*flags, "--dump-dom", url], capture_output=True, text=True, timeout=120, check=True)
    subprocess.run([*flags, f"--screenshot={shot}", url], capture_output=True, timeout=120, check=True)
    return dom.stdout, dom.stderr


def test_report_loads_in_headless_chromium(conflict_session: Path, tmp_path: Path) -> None:
    exe = _chromium()
    rep = build_session_report(conflict_session, tmp_path / "r")
    page = rep.path.with_name("harness.html")
    page.write_text(rep.path.read_text().replace("<head>", "<head>" + HARNESS, 1))
    shot = Path(os.environ.get("EXOAPP_REPORT_SHOT", tmp_path / "shot.png"))
    dom, log = _render(exe, page, shot)
    figs = re.search(r'data-figures="([^"]*)"', dom)
    errs = re.search(r'data-errors="([^"]*)"', dom)
    assert figs and errs, dom[:500]
    status = dict(f.rsplit(":", 1) for f in figs.group(1).split())
    assert status == {f: "ok" for f in rep.figures}
    assert json.loads(errs.group(1).replace("&quot;", '"')) == []
    assert "CONSOLE" not in log, log
    assert shot.stat().st_size > 50_000  # a page with figures, not a blank one


def test_the_browser_check_catches_a_missing_figure(conflict_session: Path, tmp_path: Path) -> None:
    exe = _chromium()
    rep = build_session_report(conflict_session, tmp_path / "r")
    (tmp_path / "r" / "torque.png").unlink()
    page = rep.path.with_name("harness.html")
    page.write_text(rep.path.read_text().replace("<head>", "<head>" + HARNESS, 1))
    dom, _ = _render(exe, page, tmp_path / "shot.png")
    figs = re.search(r'data-figures="([^"]*)"', dom)
    assert figs and "torque.png:broken" in figs.group(1)
    errs = re.search(r'data-errors="([^"]*)"', dom)
    assert errs and "torque.png" in errs.group(1)


# --- a patient's progress -------------------------------------------------------------------

PASSIVE_SHORT = {
    "lift_s": 0.75,
    "lower_s": 0.75,
    "n_explore": 3,
    "restarts": 1,
    "max_iterations": 6,
    "eval_repetitions": 1,
    "grid": 40,
    "tol_deg": 0.0,
}


@pytest.fixture(scope="module")
def patient(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Patient P001 through three short passive sessions, with clinical scores around them."""
    _needs_data()
    root = tmp_path_factory.mktemp("course")
    sessions, profiles = root / "sessions", root / "patients"
    add_clinical_score(profiles, "P001", "2026-12-01", 23, 1.5, "before training")
    for _ in range(3):
        _run(
            sessions,
            "passive",
            "severe-raise",
            5 * 1.5,
            mode_options={"patient": "P001", "score": "proxy", "refine": True},
            overrides={"passive": {**PASSIVE_SHORT, "profiles_dir": str(profiles)}},
        )
    add_clinical_score(profiles, "P001", "2026-12-15", 27, 1.0)
    return sessions, profiles


def test_progress_report_matches_the_sessions_summaries(patient: tuple[Path, Path], tmp_path: Path) -> None:
    sessions, profiles = patient
    rep = build_progress_report("P001", sessions, profiles, tmp_path / "p")
    data = json.loads((tmp_path / "p" / "progress.json").read_text())
    dirs = sorted(d for d in sessions.iterdir() if (d / "summary.json").exists())
    assert [r["session"] for r in data["sessions"]] == [d.name for d in dirs] and len(dirs) == 3
    for row, d in zip(data["sessions"], dirs, strict=False):
        s = json.loads((d / "summary.json").read_text())
        costs = [c["cost"] for c in s["mode_summary"]["passive"]["cycles"]]
        assert costs and row["cost"] == pytest.approx(np.mean(costs))
        assert row["tracking_rmse_deg"] == pytest.approx(np.mean(s["tracking_rmse_deg"]))
        assert row["anomaly_score"] == pytest.approx(s["anomaly_score_mean"])
        assert row["assistance_Nm"] == pytest.approx(np.mean(s["tau_e_rms_Nm"]))
        rom = s["rom_reached_deg"]
        assert row["rom_deg"] == pytest.approx(np.subtract(rom["max"], rom["min"]).tolist())
        assert row["repetitions"] == s["mode_summary"]["passive"]["repetitions"]
    assert [c["fma"] for c in data["clinical"]] == [23, 27]
    assert [c["tone"] for c in data["clinical"]] == [1.5, 1.0]
    html = rep.path.read_text()
    for d in dirs:
        assert d.name in html
    assert (tmp_path / "p" / "progress.png").stat().st_size > 20_000


def test_the_cli_enters_scores_and_writes_the_progress_report(
    patient: tuple[Path, Path], tmp_path: Path
) -> None:
    sessions, profiles = patient
    prof = tmp_path / "patients"
    shutil.copytree(profiles, prof)
    r = runner.invoke(
        app,
        [
            "patients",
            "score",
            "P001",
            "--fma",
            "30",
            "--tone",
            "1+",
            "--date",
            "2026-12-20",
            "--profiles",
            str(prof),
        ],
    )
    assert r.exit_code == 0, r.output
    assert PatientProfile.load(prof, "P001").clinical[-1] == {"date": "2026-12-20", "fma": 30, "tone": 1.5}
    before = (prof / "P001.json").read_bytes()
    for bad, msg in (
        (["--fma", "67"], "0 to 66"),
        (["--tone", "5"], "1.5"),
        (["--date", "14/12"], "YYYY-MM-DD"),
        ([], "no score given"),
    ):
        r = runner.invoke(app, ["patients", "score", "P001", *bad, "--profiles", str(prof)])
        assert r.exit_code == 2 and msg in r.output and "Traceback" not in r.output, r.output
    assert (prof / "P001.json").read_bytes() == before  # a refused score changes nothing
    r = runner.invoke(
        app,
        [
            "report",
            "--patient",
            "P001",
            "--sessions",
            str(sessions),
            "--profiles",
            str(prof),
            "--out",
            str(tmp_path / "out"),
        ],
    )
    assert r.exit_code == 0, r.output
    assert "2026-12-20" in (tmp_path / "out" / "index.html").read_text()
    r = runner.invoke(
        app, ["report", "--patient", "P404", "--sessions", str(sessions), "--profiles", str(prof)]
    )
    assert r.exit_code == 2 and "no sessions and no profile" in r.output


def test_a_score_entered_during_a_session_survives_its_save(tmp_path: Path) -> None:
    """The session loaded the profile before the score was entered and saves it after."""
    add_clinical_score(tmp_path, "P002", "2026-12-01", 20, 2.0)
    prof = PatientProfile.load(tmp_path, "P002")  # what a starting session holds
    add_clinical_score(tmp_path, "P002", "2026-12-02", 21, 2.0)  # the therapist, meanwhile
    prof.sessions.append({"ended": "now"})
    prof.save(tmp_path)  # the session ends
    again = PatientProfile.load(tmp_path, "P002")
    assert [c["date"] for c in again.clinical] == ["2026-12-01", "2026-12-02"]
    assert again.sessions == [{"ended": "now"}]


def test_damaged_clinical_scores_are_a_clear_profile_error(tmp_path: Path) -> None:
    add_clinical_score(tmp_path, "P003", "2026-12-01", 20, 2.0)
    d = json.loads((tmp_path / "P003.json").read_text())
    d["clinical"] = [{"date": "2026-12-01", "fma": "lots"}]
    (tmp_path / "P003.json").write_text(json.dumps(d))
    with pytest.raises(ExoappError, match="damaged clinical scores"):
        PatientProfile.load(tmp_path, "P003")


def test_the_viewer_layout_shows_robot_joints_score_and_events(tmp_path: Path) -> None:
    """`exoapp view` opens the blueprint the recorder stored: what a newcomer sees first."""
    from exoapp.report.view import View, blueprint_views

    s = _run(tmp_path, "hold", "hold", 0.3, overrides={"recorder": {"rerun": True}})
    views, groups = blueprint_views(s / "recording.rrd")
    assert View("3D", "robot", "/robot") in views
    assert View("TextLog", "events", "/events") in views
    assert View("TimeSeries", "anomaly score s and w(s)", "/anomaly") in views
    for i in range(1, 6):  # each joint's plots grouped in a tab of its own
        assert View("TimeSeries", f"j{i} position (rad)", f"/joints/j{i}") in views
        assert View("TimeSeries", f"j{i} torque (N·m)", f"/joints/j{i}") in views
        assert f"joint {i}" in groups
    r = runner.invoke(app, ["view", str(s), "--layout"])
    assert r.exit_code == 0 and "robot" in r.output and "joint 3" in r.output


def test_passive_and_mirror_sessions_get_their_own_figures(
    patient: tuple[Path, Path], tmp_path: Path
) -> None:
    sessions, _ = patient
    first = sorted(d for d in sessions.iterdir() if (d / "summary.json").exists())[0]
    rep = build_session_report(first, tmp_path / "passive")
    assert rep.figures[-2:] == ["passive_assistance.png", "passive_cost.png"]
    key = json.loads((tmp_path / "passive" / "report.json").read_text())["key"]
    assert key["patient"] == "P001" and key["passive_repetitions"] >= 3
    m = _run(tmp_path / "m", "mirror", "mirror-ueadl", 3.0, mode_options={"predictor": "forward"})
    rep = build_session_report(m, tmp_path / "mirror")
    assert rep.figures[-1] == "mirror.png"
    assert "RMSE against the mirrored intention" in rep.path.read_text()
