"""Bad input through the CLI: one clear line, a non-zero exit, no traceback, nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from exoapp.cli import app

BAD_CONFIGS = {
    "unknown key": ("[controller]\nK_q = 1\n", "controller.K_q: unknown key"),
    "wrong type": ("[controller]\nk_g = 'big'\n", "controller.k_g: expected a number"),
    "negative stiffness": ("[sea]\nstiffness_Nm_rad = [-300, 300, 150]\n", "sea.stiffness_Nm_rad"),
    "inverted limits": (
        "[robot]\nq_min_deg = [0, -45, -30, -5, -30]\nq_max_deg = [-10, 115, 30, 120, 30]\n",
        "inverted",
    ),
    "widened range": ("[robot]\nq_max_deg = [30, 130, 30, 120, 30]\n", "widens Table 3"),
    "not TOML": ("[controller\n", "invalid TOML"),
}

BAD_SCENARIOS = {
    "unknown patient kind": ("[patient]\nkind = 'zombie'\n", "patient.kind"),
    "event ends before it starts": (
        "[[events]]\nkind = 'tremor'\nstart_s = 5.0\nend_s = 2.0\njoints = [4]\n"
        "frequency_hz = 6.0\namplitude_deg = 2.0\n",
        "end_s",
    ),
    "joint out of range": (
        "[[events]]\nkind = 'push'\nstart_s = 1.0\nend_s = 1.1\njoints = [7]\ntorque_Nm = 3.0\n",
        "joints",
    ),
    "missing motion file": ("[motion]\nkind = 'ueadl'\nfile = 'missing.csv'\n", "file not found"),
}


def _run(tmp_path: Path, *args: str) -> tuple[int, str, Path]:
    sessions = tmp_path / "sessions"
    res = CliRunner().invoke(
        app, ["run", "--duration", "1", "--fast", "--quiet", "--sessions", str(sessions), *args]
    )
    return res.exit_code, res.output, sessions


def _assert_one_clear_line(code: int, out: str, expect: str, sessions: Path) -> None:
    assert code == 2, out
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), out
    assert expect in lines[0], out
    assert "Traceback" not in out
    assert not sessions.exists() or not any(sessions.iterdir()), "nothing written"


@pytest.mark.parametrize("case", sorted(BAD_CONFIGS))
def test_bad_config(tmp_path: Path, case: str) -> None:
    text, expect = BAD_CONFIGS[case]
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    code, out, sessions = _run(tmp_path, "--config", str(cfg))
    _assert_one_clear_line(code, out, expect, sessions)
    assert str(cfg) in out  # where


@pytest.mark.parametrize("case", sorted(BAD_SCENARIOS))
def test_bad_scenario(tmp_path: Path, case: str) -> None:
    text, expect = BAD_SCENARIOS[case]
    sc = tmp_path / "bad-scenario.toml"
    sc.write_text(text)
    code, out, sessions = _run(tmp_path, "--scenario", str(sc))
    _assert_one_clear_line(code, out, expect, sessions)
    assert str(sc) in out


def test_missing_scenario_file(tmp_path: Path) -> None:
    code, out, sessions = _run(tmp_path, "--scenario", str(tmp_path / "nope.toml"))
    _assert_one_clear_line(code, out, "not found", sessions)


def test_bad_friction_file(tmp_path: Path) -> None:
    fr = tmp_path / "friction.toml"
    fr.write_text("[friction]\nabar = [1, 2]\n")
    code, out, sessions = _run(tmp_path, "--friction", str(fr))
    _assert_one_clear_line(code, out, "friction", sessions)


@pytest.mark.parametrize(
    ("mode", "option", "expect"),
    [
        ("transparent", "gamma0=0.01", "gamma0"),
        ("track", "amplitud=3", "amplitud"),
        ("hold", "speed=2", "takes no options"),
    ],
)
def test_bad_mode_option(tmp_path: Path, mode: str, option: str, expect: str) -> None:
    code, out, sessions = _run(tmp_path, "--mode", mode, "--option", option)
    _assert_one_clear_line(code, out, expect, sessions)


def test_bad_duration(tmp_path: Path) -> None:
    code, out, sessions = _run(tmp_path, "--duration", "-3")
    _assert_one_clear_line(code, out, "duration", sessions)


# --------------------------------------------------------------------------- weights (issue 10)
# Each bad weights file through the command-line paths that load one: the detector named by the
# config, the mirroring mode's `predictor=PATH` and `exoapp eval predictor --weights`. Every case
# says what is wrong with which file; the file and its folder are left as they were.

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = {k: ROOT / "weights" / f"{k}.safetensors" for k in ("detector", "predictor")}


def _listing(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def _reshaped(src: Path, dst: Path) -> None:
    """A copy of ``src`` whose first tensor of rank >= 1 is one larger in every dimension."""
    import torch
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(src), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is not iterable)
    key = next(k for k in sorted(tensors) if tensors[k].dim() >= 1)
    tensors[key] = torch.zeros(*(d + 1 for d in tensors[key].shape))
    save_file(tensors, str(dst), metadata=meta)


def _bad_weights(tmp_path: Path, case: str, kind: str) -> tuple[Path, str]:
    """A weights file of ``case`` for a loader of model ``kind``, and what its message must say."""
    if not SHIPPED[kind].is_file():
        pytest.skip(f"{SHIPPED[kind]} missing (exoapp train {kind})")
    folder = tmp_path / "w"
    folder.mkdir()
    p = folder / f"{kind}.safetensors"
    if case == "missing":
        return folder / "absent.safetensors", "weights file not found"
    if case == "corrupt":
        p.write_bytes(SHIPPED[kind].read_bytes()[:300])  # a truncated copy
        return p, "not a readable safetensors file"
    if case == "wrong architecture":
        other = "predictor" if kind == "detector" else "detector"
        if not SHIPPED[other].is_file():
            pytest.skip(f"{SHIPPED[other]} missing")
        p.write_bytes(SHIPPED[other].read_bytes())
        return p, f"holds a '{other}' model, expected '{kind}'"
    assert case == "shapes"
    _reshaped(SHIPPED[kind], p)
    return p, "tensors do not match the architecture"


WEIGHT_CASES = ["missing", "corrupt", "wrong architecture", "shapes"]


@pytest.mark.parametrize("case", WEIGHT_CASES)
def test_bad_detector_weights_named_by_the_config(tmp_path: Path, case: str) -> None:
    weights, expect = _bad_weights(tmp_path, case, "detector")
    before = _listing(weights.parent)
    cfg = tmp_path / "detector.toml"
    cfg.write_text(f'[detector]\nenabled = true\nweights = "{weights}"\n')
    code, out, sessions = _run(tmp_path, "--config", str(cfg))
    _assert_one_clear_line(code, out, expect, sessions)
    assert str(weights) in out
    assert _listing(weights.parent) == before


def test_detector_weights_that_do_not_match_the_config(tmp_path: Path) -> None:
    """Weights trained at 200 Hz against detector.sample_rate_hz = 100: named, nothing written."""
    if not SHIPPED["detector"].is_file():
        pytest.skip("shipped detector weights missing")
    cfg = tmp_path / "detector.toml"
    cfg.write_text("[detector]\nenabled = true\nsample_rate_hz = 100.0\n")
    code, out, sessions = _run(tmp_path, "--config", str(cfg))
    _assert_one_clear_line(code, out, "detector.sample_rate_hz", sessions)
    assert "trained at 200" in out


@pytest.mark.parametrize("case", WEIGHT_CASES)
def test_bad_predictor_weights_of_a_mirroring_session(tmp_path: Path, case: str) -> None:
    weights, expect = _bad_weights(tmp_path, case, "predictor")
    before = _listing(weights.parent)
    code, out, _ = _run(tmp_path, "--mode", "mirror", "--option", f"predictor={weights}")
    assert code == 2, out
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert lines[0].startswith("error: ") and expect in lines[0] and str(weights) in lines[0], out
    assert "Traceback" not in out
    assert _listing(weights.parent) == before


def test_bad_predictor_weights_leave_no_session_folder(tmp_path: Path) -> None:
    weights, _ = _bad_weights(tmp_path, "corrupt", "predictor")
    _, _, sessions = _run(tmp_path, "--mode", "mirror", "--option", f"predictor={weights}")
    assert not sessions.exists() or not any(sessions.iterdir())


@pytest.mark.parametrize("case", ["missing", "wrong architecture", "shapes"])
def test_bad_weights_for_eval_predictor(tmp_path: Path, case: str) -> None:
    weights, expect = _bad_weights(tmp_path, case, "predictor")
    before = _listing(weights.parent)
    res = CliRunner().invoke(app, ["eval", "predictor", "--task", "circular", "--weights", str(weights)])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 2, res.output
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], res.output
    assert _listing(weights.parent) == before


# --------------------------------------------------------------------------- CSV and NPZ data
BAD_DATA = {
    "csv: missing columns": ("trial.csv", b"a,b\n1,2\n", "missing column(s)"),
    "csv: not a number": (
        "ADL001FR1angles.csv",
        b"Shoulder horiz abd-adduction,Shoulder flexion-extension,Shoulder internal-external rotation,"
        b"elbow flexion-extension,forearm pronation-supination\n1,2,x,4,5\n",
        "not a number",
    ),
    "npz: not a zip": ("trial.npz", b"PK\x03\x04 torn", "cannot read as .npz"),
    "npz: no q": ("trial.npz", None, "missing array"),
    # Junk is not offered to the pickle loader, and the message never suggests allow_pickle=True.
    "npz: junk bytes": ("trial.npz", b"\x80\x04junk that is no archive", "not an .npz file"),
}


@pytest.mark.parametrize("case", sorted(BAD_DATA))
def test_bad_data_for_eval_predictor(tmp_path: Path, case: str) -> None:
    import numpy as np

    name, content, expect = BAD_DATA[case]
    folder = tmp_path / "data"
    folder.mkdir()
    f = folder / name
    if content is None:
        np.savez(f, t=np.linspace(0.0, 1.0, 11))
    else:
        f.write_bytes(content)
    before = _listing(folder)
    res = CliRunner().invoke(app, ["eval", "predictor", "--data", str(f)])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 2, res.output
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], res.output
    assert str(f) in lines[0] and "Traceback" not in res.output and "pickle" not in res.output
    assert _listing(folder) == before


def test_malformed_motion_csv_of_a_scenario(tmp_path: Path) -> None:
    csv = tmp_path / "ADL001FR1angles.csv"
    csv.write_text("Shoulder flexion-extension\n1\n")
    sc = tmp_path / "motion.toml"
    sc.write_text(f"[motion]\nkind = 'ueadl'\nfile = '{csv}'\n")
    code, out, sessions = _run(tmp_path, "--scenario", str(sc))
    _assert_one_clear_line(code, out, "missing column(s)", sessions)
    assert str(csv) in out


# --------------------------------------------------------------------------- URDF
def test_malformed_urdf_and_wrong_joint_count() -> None:
    from exoapp.errors import RobotModelError
    from exoapp.robot.dynamics import build_full_model
    from exoapp.robot.urdf import generate_urdf, validate_urdf

    for text, expect in (
        ("<robot><link", "malformed XML"),
        (generate_urdf(0.3, 0.26).replace('name="joint4" type="revolute"', 'name="joint4" type="fixed"'),
         "found 5: joint0, joint1, joint2, joint3, joint5"),
    ):  # fmt: skip
        for load in (validate_urdf, build_full_model):
            with pytest.raises(RobotModelError, match=expect) as e:
                load(text)
            assert "\n" not in str(e.value) and e.value.hint


def test_a_session_with_a_malformed_urdf_leaves_no_folder(tmp_path: Path) -> None:
    from exoapp.errors import ExoappError
    from exoapp.sessions.recorder import SessionWriter

    with pytest.raises(ExoappError):
        SessionWriter.create(tmp_path, "hold", urdf_text="<robot><link", config={}, scenario={}, meta={})
    assert not any(tmp_path.iterdir())


# --------------------------------------------------------------------------- damaged sessions
def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def damaged_sessions(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Path]]:
    """Three 1.5 s sessions: one whole, one with a truncated summary.json, one with a torn part.

    The dict's ``"torn part"`` is the part that was torn.
    """
    root = tmp_path_factory.mktemp("sessions")
    for _ in range(3):
        res = CliRunner().invoke(
            app, ["run", "--duration", "1.5", "--fast", "--quiet", "--sessions", str(root)]
        )
        assert res.exit_code == 0, res.output
    good, summary, torn = sorted(p for p in root.iterdir() if p.is_dir())
    text = (summary / "summary.json").read_text()
    (summary / "summary.json").write_text(text[: len(text) // 2])
    # A fast 1.5 s run may finish inside one flush period and write a single part: tear the last.
    part = sorted((torn / "signals.parquet").glob("part-*.parquet"))[-1]
    data = part.read_bytes()
    part.write_bytes(data[: len(data) // 2])
    return root, {"good": good, "summary": summary, "torn": torn, "torn part": part}


def test_exoapp_sessions_names_each_damage(damaged_sessions: tuple[Path, dict[str, Path]]) -> None:
    root, s = damaged_sessions
    before = _tree(root)
    res = CliRunner().invoke(app, ["sessions", str(root)])
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output
    lines = {ln.split()[0]: ln for ln in res.output.splitlines() if ln.strip()}
    assert len(lines) == 3
    assert " complete " in lines[s["good"].name]
    assert (
        " incomplete " in lines[s["summary"].name] and "summary.json: unreadable" in lines[s["summary"].name]
    )
    assert " damaged " in lines[s["torn"].name] and f"{s['torn part'].name}: torn" in lines[s["torn"].name]
    assert _tree(root) == before


def test_the_look_before_each_run_reads_summaries_only(
    damaged_sessions: tuple[Path, dict[str, Path]],
) -> None:
    """`exoapp run` looks for unclosed sessions before it starts: it reads each summary and opens
    no part file, so a part torn after its session closed shows in `exoapp sessions` only."""
    from exoapp.sessions import readers

    root, s = damaged_sessions
    quick = {i.name: i.status for i in readers.list_sessions(root, check_parts=False)}
    assert quick == {s["good"].name: "complete", s["summary"].name: "incomplete", s["torn"].name: "complete"}
    assert readers.session_info(s["torn"]).status == "damaged"


@pytest.mark.parametrize("which", ["summary", "torn"])
def test_report_on_a_damaged_session_is_one_line(
    damaged_sessions: tuple[Path, dict[str, Path]], which: str, tmp_path: Path
) -> None:
    root, s = damaged_sessions
    before = _tree(root)
    out = tmp_path / "report"
    res = CliRunner().invoke(app, ["report", str(s[which]), "--out", str(out), "--quiet"])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 2, res.output
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    assert ("summary.json" if which == "summary" else s["torn part"].name) in lines[0]
    assert not out.exists() and _tree(root) == before


# --------------------------------------------------------------------------- damaged patient profiles
BAD_PROFILES = {
    "truncated JSON": (b'{"version": 1, "patient_id": "P1", "sta', "cannot be read"),
    "not an object": (b"[1, 2]", "not a version-1 profile"),
    "sessions not a list": (b'{"version": 1, "patient_id": "P1", "sessions": 5}', "sessions is 5"),
    "segments not lengths": (b'{"version": 1, "patient_id": "P1", "segments_m": [1, 2]}', "segments_m"),
    "state not an object": (b'{"version": 1, "patient_id": "P1", "state": [1]}', "state is [1]"),
    "a session row not an object": (b'{"version": 1, "patient_id": "P1", "sessions": [1]}', "sessions"),
    "score scale not a number": (b'{"version": 1, "patient_id": "P1", "score_scale": "x"}', "score_scale"),
    "state of the wrong shape": (
        b'{"version": 1, "patient_id": "P1", "state": {"results": 3, "best": 0}}',
        "its state does not read",
    ),
}


def _profile_dir(tmp_path: Path, case: str) -> tuple[Path, Path, bytes]:
    folder = tmp_path / "patients"
    folder.mkdir()
    content, _ = BAD_PROFILES[case]
    (folder / "P1.json").write_bytes(content)
    return folder, folder / "P1.json", content


@pytest.mark.parametrize("case", sorted(BAD_PROFILES))
def test_exoapp_patients_lists_a_damaged_profile_in_one_line(tmp_path: Path, case: str) -> None:
    folder, path, content = _profile_dir(tmp_path, case)
    res = CliRunner().invoke(app, ["patients", "--profiles", str(folder)])
    assert "Traceback" not in res.output and res.exit_code == 1, res.output  # listed, and non-zero
    (row,) = [ln for ln in res.output.splitlines() if ln.startswith("P1")]
    assert "unreadable" in row and BAD_PROFILES[case][1] in row and str(path) in row, row
    assert path.read_bytes() == content and [p.name for p in folder.iterdir()] == ["P1.json"]


@pytest.mark.parametrize("case", ["truncated JSON", "sessions not a list", "state not an object"])
def test_passive_session_refuses_a_damaged_profile(tmp_path: Path, case: str) -> None:
    folder, path, content = _profile_dir(tmp_path, case)
    cfg = tmp_path / "passive.toml"
    cfg.write_text(f'[passive]\nprofiles_dir = "{folder}"\n')
    code, out, _ = _run(tmp_path, "--mode", "passive", "--patient", "P1", "--config", str(cfg))
    assert code == 2, out
    errors = [ln for ln in out.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and str(path) in errors[0] and "Traceback" not in out, out
    assert path.read_bytes() == content, "the damaged profile is kept as it was"
    assert [p.name for p in folder.iterdir()] == ["P1.json"]


def test_a_damaged_profile_leaves_no_session_folder(tmp_path: Path) -> None:
    folder, _, _ = _profile_dir(tmp_path, "truncated JSON")
    cfg = tmp_path / "passive.toml"
    cfg.write_text(f'[passive]\nprofiles_dir = "{folder}"\n')
    _, _, sessions = _run(tmp_path, "--mode", "passive", "--patient", "P1", "--config", str(cfg))
    assert not sessions.exists() or not any(sessions.iterdir())
