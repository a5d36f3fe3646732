"""Scenarios (loader, validation, shipped files), intended motions and the healthy-arm stream."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from exoapp.backends.sim import motion as mo
from exoapp.backends.sim.scenario import (
    Scenario,
    builtin_scenarios,
    check_events_fit,
    default_scenario,
    load_scenario,
    scenario_from_dict,
)
from exoapp.config import TABLE3_Q_MAX_DEG, TABLE3_Q_MIN_DEG, dump_toml
from exoapp.data.ueadl import dataset_root
from exoapp.errors import ConfigError, DataError

Q_MIN = np.radians(TABLE3_Q_MIN_DEG)
Q_MAX = np.radians(TABLE3_Q_MAX_DEG)


def _have_ueadl() -> bool:
    try:
        dataset_root()
    except DataError:
        return False
    return True


# ---------------------------------------------------------------------------------- scenarios


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


@pytest.mark.parametrize("name", builtin_scenarios())
def test_every_shipped_scenario_loads(name: str, tmp_path: Path) -> None:
    if "ueadl" in name and not _have_ueadl():  # pragma: no cover
        pytest.skip("UE-ADL dataset not available")
    s = load_scenario(name)
    world = s.build(np.random.default_rng(0))
    q, qd = np.empty(5), np.empty(5)
    world.motion.at(1.0, q, qd)
    tau = world.patient.torque(1.0, q, qd)
    assert np.isfinite(tau).all()
    assert world.stream.read(1.0)[1] < 0.1
    # The resolved scenario reloads to the same scenario.
    dump_toml(s.to_dict(), tmp_path / "resolved.toml")
    again = load_scenario(tmp_path / "resolved.toml")
    assert again.to_dict() == s.to_dict()


def test_shipped_set() -> None:
    assert set(builtin_scenarios()) >= {
        "hold",
        "mirror-ueadl",
        "tremor",
        "excessive",
        "deviation",
        "push",
        "spasm",
        "severe-passive",
        "transparent-10dps",
    }
    for name, kind in (
        ("tremor", "tremor"),
        ("excessive", "excessive"),
        ("push", "push"),
        ("deviation", "deviation"),
        ("spasm", "spasm"),
    ):
        assert {e.KIND for e in load_scenario(name).events} == {kind}


def test_transparent_scenario_peak_speed() -> None:
    s = load_scenario("transparent-10dps")
    _, qd = s.make_motion().sample(np.arange(5.0, 30.0, 0.01))
    np.testing.assert_allclose(np.degrees(np.abs(qd).max(axis=0)), 10.0, rtol=0.01)


def test_default_scenario_and_labels() -> None:
    d = default_scenario()
    assert d.patient.kind == "healthy" and d.motion.KIND == "hold" and not d.events
    s = load_scenario("deviation")
    t = np.arange(0.0, 30.0, 0.01)
    lab = s.labels(t)
    assert lab.tolist() == [s.label(x) for x in t]
    assert lab[(t >= 8.0) & (t < 12.0)].all() and not lab[t < 8.0].any()
    assert s.active_events(9.0) == [0] and s.active_events(19.0) == [1]
    assert check_events_fit(s) == []
    assert check_events_fit(s, 15.0) == ["events[1] (deviation) starts at 18.0 s, after the run's 15.0 s"]


MINIMAL = """
name = "x"
[patient]
kind = "mild"
[motion]
kind = "sinusoid"
"""


@pytest.mark.parametrize(
    ("extra", "key", "match"),
    [
        ("colour = 'red'\n", "colour", "unknown key"),
        ("duration_s = -1.0\n", "duration_s", "out of range"),
        ("duration_s = 'long'\n", "duration_s", "expected a number"),
        ("[stream]\nrate_hz = 0.0\n", "stream.rate_hz", "out of range"),
        ("[stream]\nlatency = 0.1\n", "stream.latency", "unknown key"),
        ("[stream]\ndropout_windows_s = [[3.0, 2.0]]\n", "stream.dropout_windows_s", "start < end"),
        (
            "[[events]]\nkind = 'tremor'\nstart_s = 5.0\nend_s = 5.0\n",
            "events[0].end_s",
            "<= start_s",
        ),
        (
            "[[events]]\nkind = 'tremor'\nstart_s = 1.0\nend_s = 2.0\njoints = [6]\n",
            "events[0].joints",
            "not a joint 1-5",
        ),
        (
            "[[events]]\nkind = 'tremor'\nstart_s = 1.0\nend_s = 2.0\njoints = [2.5]\n",
            "events[0].joints",
            "not a joint 1-5",
        ),
        (
            "[[events]]\nkind = 'tremor'\nstart_s = 1.0\nend_s = 2.0\nfrequency_hz = 'fast'\n",
            "events[0].frequency_hz",
            "expected a number",
        ),
        (
            "[[events]]\nkind = 'tremor'\nstart_s = 1.0\nend_s = 2.0\nwobble = 1\n",
            "events[0].wobble",
            "unknown key",
        ),
        (
            "[[events]]\nkind = 'quake'\nstart_s = 1.0\nend_s = 2.0\n",
            "events[0].kind",
            "unknown event kind",
        ),
        ("[[events]]\nkind = 'push'\nend_s = 2.0\n", "events[0].start_s", "required"),
        (
            "[[events]]\nkind = 'excessive'\nstart_s = 1.0\nend_s = 2.0\ndirection = 'up'\n",
            "events[0].direction",
            "expected 'max', 'min'",
        ),
        (
            "[[events]]\nkind = 'deviation'\nstart_s = 1.0\nend_s = 2.0\njoints = [2, 4]\n"
            "offset_deg = [1.0, 2.0, 3.0]\n",
            "events[0].offset_deg",
            "3 values for 2 joints",
        ),
        (
            "[[events]]\nkind = 'tremor'\nstart_s = 1.0\nend_s = 2.0\ngain_Nm_rad = -3.0\n",
            "events[0].gain_Nm_rad",
            "out of range",
        ),
    ],
)
def test_loader_rejects(tmp_path: Path, extra: str, key: str, match: str) -> None:
    # Top-level keys must come before the first table, so put them first.
    text = extra + MINIMAL if not extra.startswith("[") else MINIMAL + extra
    path = write(tmp_path, text)
    with pytest.raises(ConfigError, match=match) as e:
        load_scenario(path)
    assert e.value.key == key
    assert str(path) in str(e.value)


@pytest.mark.parametrize(
    ("table", "key", "match"),
    [
        (
            "[patient]\nkind = 'mild'\nK_h_Nm_rad = [9, -9, 2, 7, 1]\n",
            "patient.K_h_Nm_rad",
            "out of range",
        ),
        (
            "[patient]\nkind = 'mild'\nbody_mass_kg = true\n",
            "patient.body_mass_kg",
            "expected a number",
        ),
        ("[patient]\nkind = 'zombie'\n", "patient.kind", "unknown patient kind"),
        ("[motion]\nkind = 'sinusoid'\nradius_deg = 3.0\n", "motion.radius_deg", "unknown key"),
        (
            "[motion]\nkind = 'sinusoid'\namplitude_deg = [1, 2]\n",
            "motion.amplitude_deg",
            "expected 5 values",
        ),
        (
            "[motion]\nkind = 'hold'\nstart_deg = [0, 0, 0, 150, 0]\n",
            "motion.start_deg",
            "joint 4: 150.0 deg outside Table 3",
        ),
        ("[motion]\nkind = 'spiral'\n", "motion.kind", "unknown motion kind"),
        ("[motion]\nkind = 'ueadl'\nfile = 'missing.csv'\n", "motion.file", "file not found"),
        ("[motion]\nkind = 'ueadl'\n", "motion.file", "required"),
        (
            "[motion]\nkind = 'ueadl'\nfile = 'ueadl:ADL001/NOPE.csv'\n",
            "motion.file",
            "file not found",
        ),
        (
            "[motion]\nkind = 'free'\nbandwidth_hz = 0.05\nloop_s = 20.0\n",
            "motion.n_components",
            "do not fit",
        ),
    ],
)
def test_loader_rejects_tables(tmp_path: Path, table: str, key: str, match: str) -> None:
    if "ueadl:" in table and not _have_ueadl():  # pragma: no cover
        pytest.skip("UE-ADL dataset not available (the error would name the dataset instead)")
    path = write(tmp_path, table)
    with pytest.raises(ConfigError, match=match) as e:
        load_scenario(path)
    assert e.value.key == key
    assert str(path) in str(e.value)


def test_unknown_builtin_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_scenario(write(tmp_path, "[patient\n"))


def test_relative_file_and_ueadl_prefix(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t = np.arange(0, 2.0, 0.01)
    q = np.zeros((len(t), 5))
    q[:, 3] = 0.5 + 0.3 * np.sin(t)
    (tmp_path / "data").mkdir()
    np.savez(tmp_path / "data" / "trial.npz", t=t, q=q)
    s = load_scenario(write(tmp_path, "[motion]\nkind = 'ueadl'\nfile = 'data/trial.npz'\nend = 'hold'\n"))
    assert s.motion.file == str((tmp_path / "data" / "trial.npz").resolve())
    qq, _ = s.make_motion().sample([0.0, 100.0])
    assert qq[1, 3] == pytest.approx(0.5 + 0.3 * math.sin(t[-1]), abs=0.05)
    # ueadl: resolves inside $EXOAPP_UEADL.
    root = tmp_path / "ds"
    (root / "ADL001").mkdir(parents=True)
    header = (
        "Finger Velocity,Scap_X,Scap_Y,Scap_Z,Shoulder horiz abd-adduction,"
        "Shoulder flexion-extension,Shoulder internal-external rotation,"
        "elbow flexion-extension,forearm pronation-supination,wrist flexion-extension,"
        "wrist radial-ulnar deviation"
    )
    body = "\n".join(",".join(["0"] * 7 + [str(30 + k)] + ["0"] * 3) for k in range(20))
    (root / "ADL001" / "ADL001FR1angles.csv").write_text(header + "\n" + body, encoding="utf-8")
    monkeypatch.setenv("EXOAPP_UEADL", str(root))
    s2 = load_scenario(
        write(
            tmp_path,
            "[motion]\nkind = 'ueadl'\nfile = 'ueadl:ADL001/ADL001FR1angles.csv'\n",
            "u.toml",
        )
    )
    assert Path(s2.motion.file).parent == (root / "ADL001").resolve()
    s2.make_motion()
    monkeypatch.setenv("EXOAPP_UEADL", str(tmp_path / "nowhere"))
    with pytest.raises(ConfigError, match="not a folder") as e:
        load_scenario(tmp_path / "u.toml")
    assert e.value.key == "motion.file"


def test_scalar_shorthands() -> None:
    s = scenario_from_dict(
        {
            "events": [
                {"kind": "push", "start_s": 1.0, "end_s": 1.1, "joints": 4, "torque_Nm": 5.0},
                {"kind": "excessive", "start_s": 2.0, "end_s": 3.0, "joints": [1], "direction": 1},
            ]
        }
    )
    assert s.events[0].joints == (4,) and s.events[0].torque_Nm == (5.0,)
    assert s.events[1].direction == "max"
    assert isinstance(s, Scenario) and s.name == "scenario"


def test_segment_lengths_override() -> None:
    s = scenario_from_dict({"patient": {"kind": "healthy", "upper_arm_m": 0.33}})
    assert s.segment_lengths(0.30, 0.26) == (0.33, 0.26)
    assert s.make_patient(upper_arm_m=0.30).upper_arm_m == 0.33


# ------------------------------------------------------------------------------------ motions

MOTIONS = [
    mo.HoldMotionConfig(),
    mo.SinusoidMotionConfig(),
    mo.SinusoidMotionConfig(
        amplitude_deg=(40.0, 80.0, 40.0, 80.0, 40.0), period_s=(5.0, 7.0, 3.0, 6.0, 4.0)
    ),  # driven into the soft clip
    mo.CircleMotionConfig(),
    mo.LemniscateMotionConfig(reverse=True),
    mo.FreeMotionConfig(seed=4),
]


@pytest.mark.parametrize("cfg", MOTIONS, ids=lambda c: c.KIND)
def test_motion_in_table3_and_smooth(cfg: object) -> None:
    m = cfg.build()  # type: ignore[attr-defined]
    t = np.arange(0.0, 25.0, 0.002)
    q, qd = m.sample(t)
    margin = math.radians(mo.MARGIN_DEG)
    assert (q >= Q_MIN + margin - 1e-9).all() and (q <= Q_MAX - margin + 1e-9).all()
    np.testing.assert_allclose(q[0], m.start)
    # q̇ is the derivative of q: central differences agree.
    fd = (q[2:] - q[:-2]) / (t[2:] - t[:-2])[:, None]
    scale = max(1.0, float(np.abs(qd).max()))
    assert np.abs(fd - qd[1:-1]).max() < 2e-3 * scale
    # Continuity: no jumps between consecutive samples.
    assert np.abs(np.diff(q, axis=0)).max() < 0.01


def test_motion_start_and_ramp() -> None:
    start = np.radians([-20.0, 0.0, 0.0, 20.0, 0.0])
    m = mo.SinusoidMotionConfig(start_deg=(-20.0, 0.0, 0.0, 20.0, 0.0), ramp_s=3.0).build()
    q, qd = m.sample([0.0, 3.0, 9.0])
    np.testing.assert_allclose(q[0], start)
    np.testing.assert_allclose(qd[0], 0.0, atol=1e-12)
    c = np.radians([-10.0, 30.0, 0.0, 45.0, 0.0])
    a = np.radians([0.0, 20.0, 0.0, 20.0, 0.0])
    np.testing.assert_allclose(q[2], c + a * np.sin(2 * math.pi * 9.0 / 8.0), atol=1e-12)


def test_circle_is_in_the_2_4_plane() -> None:
    m = mo.CircleMotionConfig(amplitude_deg=(15.0, 15.0), period_s=4.0, ramp_s=0.0).build()
    q, _ = m.sample(np.arange(0, 8, 0.01))
    c = np.radians([-10.0, 40.0, 0.0, 60.0, 0.0])
    np.testing.assert_allclose(q[:, [0, 2, 4]], np.tile(c[[0, 2, 4]], (len(q), 1)), atol=1e-9)
    r = np.hypot(q[:, 1] - c[1], q[:, 3] - c[3])
    np.testing.assert_allclose(r[50:], math.radians(15.0), rtol=1e-4)
    # Periodic: one period later it is back.
    np.testing.assert_allclose(m.sample([1.3])[0], m.sample([5.3])[0], atol=1e-9)


def test_free_motion_is_deterministic_and_in_its_box() -> None:
    cfg = mo.FreeMotionConfig(seed=11)
    a, _ = cfg.build().sample(np.arange(0, 30, 0.05))
    b, _ = cfg.build().sample(np.arange(0, 30, 0.05))
    np.testing.assert_array_equal(a, b)
    c, _ = mo.FreeMotionConfig(seed=12).build().sample(np.arange(0, 30, 0.05))
    assert not np.allclose(a, c)
    lo, hi = np.radians(cfg.range_min_deg), np.radians(cfg.range_max_deg)
    assert (a >= lo - 1e-9).all() and (a <= hi + 1e-9).all()
    assert (a.max(0) - a.min(0) > 0.3 * (hi - lo)).all()  # it does move


def test_recorded_motion_loops_and_holds() -> None:
    t = np.arange(0, 3.0, 0.01)
    q = np.zeros((len(t), 5))
    q[:, 1] = 0.2 + 0.5 * np.sin(t)
    q[:, 3] = 0.3 + 2.0 * t / 3.0  # up to 2.3 rad: beyond the elbow's 120 deg, soft-clipped
    start = np.radians([-10.0, 10.0, 0.0, 30.0, 0.0])
    loop = mo.recorded_motion(t, q, start=start, ramp_s=1.0, end="loop", return_s=1.0)
    period = t[-1] + 1.0
    a, _ = loop.sample([1.5, 1.5 + period, 1.5 + 3 * period])
    np.testing.assert_allclose(a[0], a[1], atol=1e-9)
    np.testing.assert_allclose(a[0], a[2], atol=1e-9)
    ts = np.arange(0, 12, 0.001)
    qq, qd = loop.sample(ts)
    np.testing.assert_allclose(qq[0], start)
    assert qq[:, 3].max() <= Q_MAX[3] - math.radians(mo.MARGIN_DEG)
    fd = np.gradient(qq, ts, axis=0)
    assert np.abs(fd - qd)[1:-1].max() < 0.01
    hold = mo.recorded_motion(t, q, start=None, ramp_s=0.0, end="hold", return_s=1.0)
    end, end_v = hold.sample([100.0, 200.0])
    np.testing.assert_array_equal(end[0], end[1])
    np.testing.assert_array_equal(end_v, 0.0)
    fast = mo.recorded_motion(t, q, start=None, ramp_s=0.0, end="hold", return_s=1.0, time_scale=2.0)
    assert fast.duration_s == pytest.approx(t[-1] / 2)
    np.testing.assert_allclose(fast.sample([0.5])[0], hold.sample([1.0])[0], atol=1e-6)


@pytest.mark.skipif(not _have_ueadl(), reason="UE-ADL dataset not available")
def test_ueadl_motion_from_the_dataset() -> None:
    m = load_scenario("mirror-ueadl").make_motion()
    q, qd = m.sample(np.arange(0, 20, 0.005))
    margin = math.radians(mo.MARGIN_DEG)
    assert (q >= Q_MIN + margin - 1e-9).all() and (q <= Q_MAX - margin + 1e-9).all()
    assert np.abs(qd).max() < 3.0


def test_motion_call_cost() -> None:
    import time

    out_q, out_qd = np.empty(5), np.empty(5)
    for cfg in MOTIONS:
        m = cfg.build()  # type: ignore[attr-defined]
        t0 = time.perf_counter()
        for k in range(2000):
            m.at(k * 1e-3, out_q, out_qd)
        assert (time.perf_counter() - t0) / 2000 < 50e-6


# ------------------------------------------------------------------------------------- stream


def test_mirror_is_an_involution() -> None:
    q = np.array([-0.5, 0.7, 0.2, 1.0, -0.3])
    left = mo.mirror(q)
    np.testing.assert_array_equal(left, [0.5, 0.7, -0.2, 1.0, 0.3])
    np.testing.assert_array_equal(mo.mirror(left), q)


def test_stream_rate_latency_and_convention() -> None:
    m = mo.SinusoidMotionConfig().build()
    cfg = mo.StreamConfig(rate_hz=50.0, latency_s=0.03, noise_deg=0.0)
    s = mo.MotionStream(m, cfg, np.random.default_rng(0))
    q0, age0 = s.read(0.0)
    assert age0 == math.inf
    np.testing.assert_allclose(q0, mo.mirror(m.start))
    ages, changes, prev = [], 0, None
    for k in range(30, 3000):
        t = k * 1e-3
        q, age = s.read(t)
        ages.append(age)
        if prev is not None and not np.array_equal(prev, q):
            changes += 1
        prev = q.copy()
        t_cap = t - age
        assert t_cap == pytest.approx(round(t_cap * 50) / 50, abs=1e-9)  # on the 50 Hz grid
        expect, _ = m.sample([t_cap])
        np.testing.assert_allclose(q, mo.mirror(expect[0]), atol=1e-12)
    assert min(ages) == pytest.approx(0.03, abs=1e-9)
    assert max(ages) < 0.03 + 1 / 50 + 1e-9
    assert changes == pytest.approx(2.97 * 50, abs=2)


def test_stream_dropout_window_ages_grow() -> None:
    m = mo.HoldMotion(np.zeros(5))
    cfg = mo.StreamConfig(rate_hz=100.0, latency_s=0.0, noise_deg=0.0, dropout_windows_s=((1.0, 1.5),))
    s = mo.MotionStream(m, cfg, np.random.default_rng(0))
    ages = {t: s.read(t)[1] for t in np.round(np.arange(0.9, 1.7, 0.001), 6)}
    assert ages[1.2] == pytest.approx(0.21, abs=1e-6)  # last sample captured at 0.99 s
    assert ages[1.499] == pytest.approx(0.509, abs=1e-6)
    assert ages[1.5] == pytest.approx(0.0, abs=1e-9)
    assert max(a for t, a in ages.items() if t < 1.0) < 0.01


def test_stream_random_dropouts_and_noise_are_deterministic() -> None:
    m = mo.SinusoidMotionConfig().build()
    cfg = mo.StreamConfig(rate_hz=100.0, latency_s=0.01, noise_deg=0.5, dropout_prob=0.2)

    def run(step: float, seed: int = 3) -> dict[float, tuple[np.ndarray, float]]:
        s = mo.MotionStream(m, cfg, np.random.default_rng(seed))
        return {round(t, 6): (s.read(t)[0].copy(), s.read(t)[1]) for t in np.arange(0.05, 20.0, step)}

    fine = run(0.001)
    coarse = run(0.01)
    # The same Generator gives the same samples whatever the read pattern.
    for t, (q, age) in coarse.items():
        if t in fine:
            np.testing.assert_array_equal(fine[t][0], q)
            assert fine[t][1] == pytest.approx(age)
    ages = np.array([a for _, a in fine.values()])
    assert ages.max() > 0.01 + 0.02  # some samples dropped
    # Noise: residual against the mirrored motion has about the configured sigma.
    res = []
    for t, (q, age) in list(fine.items())[::10]:
        ref, _ = m.sample([t - age])
        res.append(q - mo.mirror(ref[0]))
    assert np.std(res) == pytest.approx(math.radians(0.5), rel=0.15)
    other = run(0.01, seed=4)
    assert any(not np.array_equal(other[t][0], coarse[t][0]) for t in coarse)
    with pytest.raises(ValueError, match="went back"):
        s = mo.MotionStream(m, cfg, np.random.default_rng(0))
        s.read(2.0)
        s.read(1.0)


def test_world_protocol_and_app_config() -> None:
    from exoapp.config import AppConfig

    s = load_scenario("tremor")
    cfg = AppConfig()
    world = s.make_world(s.apply_to(cfg), np.random.default_rng(0))
    q, qd, tau, q_h = s.start_pose(), np.zeros(5), np.empty(5), np.empty(5)
    world.interaction_torque(11.0, q, qd, tau)
    np.testing.assert_array_equal(tau, world.patient.torque(11.0, q, qd))
    age = world.healthy_side(1.0, q_h)
    assert 0.02 <= age < 0.03 + 1e-9
    assert world.label(12.0) and not world.label(5.0)
    assert s.apply_to(cfg) is cfg  # no patient lengths: the robot config is unchanged
    tall = scenario_from_dict({"patient": {"upper_arm_m": 0.36, "forearm_m": 0.31}})
    assert (tall.apply_to(cfg).robot.upper_arm_m, tall.apply_to(cfg).robot.forearm_m) == (
        0.36,
        0.31,
    )
    off = scenario_from_dict({"stream": {"enabled": False}}).build(np.random.default_rng(0))
    assert off.healthy_side(1.0, q_h) == math.inf and np.isnan(q_h).all()
