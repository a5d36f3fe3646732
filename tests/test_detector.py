"""The anomaly detector (issue 7): windows, DDPM/DDIM algebra, ∂s/∂τ_e, weights, live use, the eval.

The "Must show" items on the shipped weights are at the end: tremor AUC ≥ 0.99 with the VAE lower,
the score back to normal within 1 s, the card's AUC reproduced, and Figure 15 (w(s) drops and the
interaction torque is lower than with constant impedance). The full three-scenario eval is marked
slow (it runs six sessions); ``exoapp eval detector`` is the command behind the card.
"""

from __future__ import annotations

import math
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import torch

from exoapp.backends.base import Sensors
from exoapp.detect.diffusion import (
    GRAD_SAMPLES,
    NU,
    T_P,
    AnomalyDetector,
    DiffusionModel,
    cosine_alpha_bar,
    linear_alpha_bar,
)
from exoapp.detect.evaluate import roc_auc
from exoapp.detect.live import DetectorError, LiveDetector
from exoapp.detect.vae import VaeDetector, VAEModel
from exoapp.detect.windows import L_S, N_C, TAU_E, block_means, sliding
from exoapp.errors import ExoappError

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "weights" / "detector.safetensors"
SHIPPED_VAE = ROOT / "weights" / "vae.safetensors"
SCENARIOS = ROOT / "exoapp" / "scenarios"

torch.set_num_threads(1)


def _need_ueadl() -> None:
    from exoapp.data.ueadl import dataset_root
    from exoapp.errors import DataError

    try:
        dataset_root()
    except DataError as e:
        pytest.skip(f"UE-ADL dataset absent: {e}")


class _FakeScorer:
    sample_rate_hz = 200.0
    path = None

    def __init__(self, value: float = 0.1) -> None:
        self.value = value
        self.seen: list[np.ndarray] = []

    def score(self, w: np.ndarray) -> float:
        self.seen.append(w.copy())
        return self.value

    def score_and_grad(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        self.seen.append(w.copy())
        return self.value, np.full(5, self.value)


def _random_detector(seed: int = 0, **kw: object) -> AnomalyDetector:
    torch.manual_seed(seed)
    m = DiffusionModel(16)
    m.norm_std.fill_(0.5)
    return AnomalyDetector(m, {"sample_rate_hz": 100.0}, **kw)  # type: ignore[arg-type]


# ------------------------------------------------------------------ windows and the live ring
def test_live_ring_equals_offline_windows() -> None:
    rng = np.random.default_rng(1)
    ticks = rng.normal(size=(2000, N_C))
    live = LiveDetector(_FakeScorer(), loop_rate_hz=1000.0, rate_hz=20.0)
    s = Sensors()
    samples = block_means(ticks, 5)
    for k in range(len(ticks)):
        x = ticks[k]
        s.q[:], s.qd[:], s.theta[:], s.thetad[:], s.tau_e[:] = x[0:5], x[5:10], x[10:13], x[13:16], x[16:21]
        live.push(s)
        if k == 499 - 5:
            assert live.window() is None  # 99 samples: not full, no score (Algorithm 2, line 5)
        if (k + 1) % 185 == 0 and (k + 1) >= 500:
            n = (k + 1) // 5
            w = live.window()
            assert w is not None
            np.testing.assert_allclose(w, samples[n - L_S : n], rtol=0, atol=1e-12)
    np.testing.assert_allclose(sliding(samples, 1)[-1], samples[-L_S:])


def test_push_is_cheap_and_allocates_nothing() -> None:
    live = LiveDetector(_FakeScorer(), loop_rate_hz=1000.0, rate_hz=20.0)
    s = Sensors()
    for _ in range(3000):
        live.push(s)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    t0 = time.perf_counter()
    for _ in range(5000):
        live.push(s)
    dt = (time.perf_counter() - t0) / 5000
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(st.size_diff for st in after.compare_to(before, "filename") if "live.py" in str(st.traceback))
    assert grown < 512, f"push() kept {grown} bytes"
    assert dt < 50e-6, f"push() took {dt * 1e6:.1f} µs"


def test_worker_publishes_and_refuses_nan() -> None:
    sc = _FakeScorer(0.3)
    live = LiveDetector(sc, loop_rate_hz=1000.0, rate_hz=20.0)
    s = Sensors()
    live.fn(0.0)
    assert live.score == 0.0 and not sc.seen  # not full: nothing scored
    for _ in range(500):
        live.push(s)
    live.fn(1.0)
    assert live.score == 0.3 and live.grad_tau_e.shape == (5,)
    sc.value = math.nan
    with pytest.raises(DetectorError, match="anomaly score nan"):
        live.fn(1.05)
    assert live.score == 0.3  # the NaN never reached w(s)


# ------------------------------------------------------------------ the DDPM / DDIM algebra
def test_schedules() -> None:
    ab = cosine_alpha_bar(T_P)
    assert ab[0] == 1.0 and len(ab) == T_P + 1
    assert torch.all(ab[1:] < ab[:-1])
    assert 0.2 < float(ab[NU]) < 0.5
    assert float(ab[T_P]) < 1e-4
    lin = linear_alpha_bar(T_P, 1e-4, 0.01)
    betas = 1 - lin[1:] / lin[:-1]
    torch.testing.assert_close(betas, torch.linspace(1e-4, 0.01, T_P, dtype=torch.float64))
    assert float(lin[NU]) == pytest.approx(math.exp(-sum(np.linspace(1e-4, 0.01, T_P)[:NU])), rel=0.01)


@pytest.mark.parametrize("steps", [1, 3, 10, 60])
def test_ddim_with_the_true_noise_gives_back_x0(steps: int) -> None:
    """If ε_Ψ returned the noise actually in x_t, every DDIM step lands on the same x0: s = 0."""
    m = DiffusionModel(16)
    rng = torch.Generator().manual_seed(steps)
    x0 = torch.randn(3, L_S, N_C, generator=rng)
    ab = m.alpha_bar

    def oracle(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        a = ab[int(t[0])]
        return (x - a.sqrt() * x0) / (1 - a).sqrt()

    rec = m.reconstruct(x0, steps, None, oracle)
    torch.testing.assert_close(rec, x0, atol=1e-4, rtol=0)
    # and a wrong ε moves it: the score can fail
    rec_bad = m.reconstruct(x0, steps, None, lambda x, t: torch.zeros_like(x))
    assert float(torch.mean((rec_bad - x0) ** 2)) > 1e-2


def test_fixed_noise_reproducible_and_random_noise_not() -> None:
    rng = np.random.default_rng(0)
    w = rng.normal(size=(L_S, N_C))
    fixed = _random_detector(fixed_noise=True)
    assert fixed.score(w) == fixed.score(w)
    rand = _random_detector(fixed_noise=False, seed=3)
    assert rand.score(w) != rand.score(w)
    # the traced single-window path agrees with the eager batch path
    assert fixed.score(w) == pytest.approx(float(fixed.score_windows(w[None])[0]), rel=1e-4)


def test_grad_tau_e_matches_finite_differences() -> None:
    det = _random_detector(ddim_steps=4)
    rng = np.random.default_rng(2)
    w = rng.normal(size=(L_S, N_C))
    s, g = det.score_and_grad(w)
    assert s == pytest.approx(det.score(w), rel=1e-4)
    h = 0.05
    fd = np.empty(5)
    for j in range(5):
        wp, wm = w.copy(), w.copy()
        wp[-10:, TAU_E.start + j] += h
        wm[-10:, TAU_E.start + j] -= h
        fd[j] = (det.score(wp) - det.score(wm)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=0.05, atol=1e-4 * np.abs(fd).max())


def test_single_window_path_matches_the_eager_module() -> None:
    """score and score_and_grad of one window (ε_Ψ traced, frozen without the gradient) against the
    eager module through the same Algorithm 2, the gradient by autograd with the weights' own."""
    det = _random_detector(ddim_steps=3)
    w = np.random.default_rng(3).normal(size=(L_S, N_C))
    s, g = det.score_and_grad(w)
    x = det._norm(torch.from_numpy(w))[None]
    with torch.inference_mode():
        s_eager = (float(det.model.raw_scores(x, det.ddim_steps)[0]) - det.offset) * det.gain
    assert det.score(w) == pytest.approx(s_eager, rel=1e-5) and s == pytest.approx(s_eager, rel=1e-5)
    delta = torch.zeros(5, dtype=torch.float64, requires_grad=True)
    shifted = torch.from_numpy(w).clone()
    shifted[-GRAD_SAMPLES:, TAU_E] = shifted[-GRAD_SAMPLES:, TAU_E] + delta
    with torch.enable_grad():
        s_e = (det.model.raw_scores(det._norm(shifted)[None], det.ddim_steps)[0] - det.offset) * det.gain
        (g_eager,) = torch.autograd.grad(s_e, delta)
    np.testing.assert_allclose(g, g_eager.numpy(), rtol=1e-4, atol=1e-6 * np.abs(g).max())
    # the scorer's network gets no gradient of its own weights
    assert not any(p.requires_grad for p in det.model.parameters())


def test_vae_has_the_same_interface() -> None:
    torch.manual_seed(0)
    det = VaeDetector(VAEModel(16), {"sample_rate_hz": 100.0}, None, None)
    w = np.random.default_rng(0).normal(size=(L_S, N_C))
    s, g = det.score_and_grad(w)
    assert s == pytest.approx(det.score(w), rel=1e-5) and g.shape == (5,) and np.all(np.isfinite(g))


def test_roc_auc_against_pairs() -> None:
    rng = np.random.default_rng(0)
    s = np.round(rng.normal(size=300), 1)  # ties
    y = rng.random(300) < 0.3
    pos, neg = s[y], s[~y]
    pairs = (pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean()
    assert roc_auc(s, y) == pytest.approx(pairs, abs=1e-12)
    assert roc_auc(y.astype(float), y) == 1.0
    assert math.isnan(roc_auc(s, np.zeros(300, bool)))


# ------------------------------------------------------------------ data -> training -> weights
@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    _need_ueadl()
    from exoapp.detect.data import generate
    from exoapp.detect.training import train_detector

    d = tmp_path_factory.mktemp("det")
    generate(d / "data", seed=5, duration_s=6.0, n_ueadl=1, n_synthetic=1, n_val=0)
    out = {}
    for kind in ("diffusion", "vae"):
        out[kind] = d / f"{kind}.safetensors"
        card = train_detector(kind, d / "data", out[kind], seed=0, epochs=1, batch_size=64)
        assert card is not None and card["seed"] == 0
        assert card["metrics"]["calibration"]["score_p99"] == pytest.approx(0.25, rel=1e-3)
    return out


def test_weights_load_and_reject_the_wrong_kind(tiny_weights: dict[str, Path], tmp_path: Path) -> None:
    from exoapp.learn.weights import WeightsError, load_card

    det = AnomalyDetector.load(tiny_weights["diffusion"], ddim_steps=5)
    assert det.gain > 0 and det.sample_rate_hz == 200.0
    assert load_card(tiny_weights["diffusion"])["arch"]["channels"][16] == "tau_e_1"
    VaeDetector.load(tiny_weights["vae"])
    with pytest.raises(WeightsError, match="expected 'detector'"):
        AnomalyDetector.load(tiny_weights["vae"])
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a weights file")
    with pytest.raises(WeightsError, match="not a readable"):
        AnomalyDetector.load(bad)


def test_session_records_the_live_score_and_w(tiny_weights: dict[str, Path], tmp_path: Path) -> None:
    from exoapp.runtime.session import RunOptions, run_session
    from exoapp.sessions.readers import signals_numpy

    p = run_session(
        RunOptions(
            mode="hold",
            scenario=SCENARIOS / "hold.toml",
            duration_s=3.0,
            sessions_dir=tmp_path,
            overrides={
                "detector": {"enabled": True, "weights": str(tiny_weights["diffusion"]), "ddim_steps": 2},
                "recorder": {"rerun": False},
            },
        )
    )
    d = signals_numpy(p, ["t", "anomaly_score", "w"])
    t, s, w = d["t"], d["anomaly_score"], d["w"]
    fill_s = L_S / 200.0  # the window is full after L_s samples at the weights' 200 Hz
    assert np.all(s[t < fill_s - 0.01] == 0.0) and np.all(s[(t > fill_s + 0.1) & (t < 1.5)] != 0.0)
    changes = np.flatnonzero(np.diff(s[(t > fill_s + 0.1) & (t < 1.5)]) != 0)
    assert len(changes) >= 10  # rescored at 20 Hz
    from exoapp.config import ControllerConfig
    from exoapp.control.impedance import weighting

    k = np.flatnonzero(t > 1.2)[0]  # w(s) of the recorded score, eq. (40)
    assert w[k] == pytest.approx(weighting(float(s[k]), ControllerConfig()))
    # hold is none of the modes the weights were trained on: the session says so, once.
    from exoapp.detect.live import trained_modes
    from exoapp.sessions.readers import read_events

    trained = trained_modes(tiny_weights["diffusion"])
    assert trained is not None and "hold" not in trained and "transparent" in trained
    (ev,) = [e for e in read_events(p) if e["kind"] == "detector.untrained_mode"]
    assert ev["trained_modes"] == sorted(trained) and "not on hold" in ev["message"]


def test_trained_modes_come_from_the_model_card(tmp_path: Path) -> None:
    import json

    from exoapp.detect.live import trained_modes

    w = tmp_path / "det.safetensors"
    assert trained_modes(w) is None  # no card
    card = tmp_path / "det.card.json"
    card.write_text("{not json")
    assert trained_modes(w) is None
    names = ["20261214-195052-transparent", "20261214-195300-track", "20261214-195301-track", "odd"]
    card.write_text(json.dumps({"sessions": [{"session": n} for n in names]}))
    assert trained_modes(w) == {"transparent", "track"}
    card.write_text(json.dumps({"sessions": []}))
    assert trained_modes(w) is None
    assert trained_modes(None) is None


def test_detector_failure_makes_a_safe_stop(
    tiny_weights: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from exoapp.detect import live
    from exoapp.runtime.session import RunOptions, run_session
    from exoapp.sessions.readers import read_summary, signals_numpy

    monkeypatch.setattr(live, "load_scorer", lambda *a, **k: _FakeScorer(math.inf))
    p = run_session(
        RunOptions(
            mode="hold",
            scenario=SCENARIOS / "hold.toml",
            duration_s=4.0,
            sessions_dir=tmp_path,
            overrides={"detector": {"enabled": True}, "recorder": {"rerun": False}},
        )
    )
    summ = read_summary(p)
    assert "detector" in str(summ), summ
    assert np.all(np.isfinite(signals_numpy(p, ["w"])["w"]))


def test_missing_weights_fail_before_writing(tmp_path: Path) -> None:
    from exoapp.errors import ExoappError
    from exoapp.runtime.session import RunOptions, run_session

    with pytest.raises(ExoappError, match="not found"):
        run_session(
            RunOptions(
                mode="hold",
                duration_s=1.0,
                sessions_dir=tmp_path / "s",
                overrides={"detector": {"enabled": True, "weights": str(tmp_path / "x.safetensors")}},
            )
        )
    assert not (tmp_path / "s").exists() or not any((tmp_path / "s").iterdir())


# ------------------------------------------------------------------ Must show, on the shipped weights
def _shipped() -> None:
    if not SHIPPED.is_file() or not SHIPPED_VAE.is_file():
        pytest.skip("shipped weights missing (exoapp train detector / exoapp train vae)")


def test_shipped_tremor_auc_recovery_and_card(tmp_path: Path) -> None:
    """Tremor: AUC ≥ 0.99, the VAE lower, score back to normal within 1 s; the card's AUC reproduced."""
    _shipped()
    from exoapp.detect.evaluate import evaluate
    from exoapp.learn.weights import load_card

    card_eval = load_card(SHIPPED)["metrics"]["eval"]
    r = evaluate(
        [SCENARIOS / "tremor.toml"],
        seed=card_eval["seed"],
        mode=card_eval["mode"],
        ddim_steps=card_eval["ddim_steps"],
        sessions_dir=tmp_path,
        impedance=None,
    )
    tr = r["scenarios"]["tremor"]
    assert tr["diffusion"]["auc"] >= 0.99
    assert tr["vae"]["auc"] < tr["diffusion"]["auc"]
    assert tr["diffusion"]["recovery_max_s"] <= 1.0
    card = card_eval["scenarios"]["tremor"]
    assert tr["diffusion"]["auc"] == pytest.approx(card["auc"], abs=1e-9)
    vcard = load_card(SHIPPED_VAE)["metrics"]["eval"]["scenarios"]["tremor"]
    assert tr["vae"]["auc"] == pytest.approx(vcard["auc"], abs=1e-9)


def test_shipped_figure15_w_drops_and_torque_is_lower(tmp_path: Path) -> None:
    _shipped()
    from exoapp.detect.evaluate import CONFLICT_SCENARIO, impedance_check

    r = impedance_check(CONFLICT_SCENARIO, seed=0, weights=None, ddim_steps=0, sessions_dir=tmp_path)
    assert r["w_drops"], r
    assert r["variable"]["tau_e_rms_event_Nm"] < r["constant"]["tau_e_rms_event_Nm"], r


@pytest.mark.slow
def test_shipped_deviation_auc(tmp_path: Path) -> None:
    _shipped()
    from exoapp.detect.evaluate import evaluate

    r = evaluate([SCENARIOS / "deviation.toml"], sessions_dir=tmp_path, impedance=None, models=("diffusion",))
    dev = r["scenarios"]["deviation"]["diffusion"]
    assert dev["auc"] >= 0.95, dev
    assert dev["recovery_max_s"] <= 1.0, dev


@pytest.mark.slow
def test_shipped_excessive_auc(tmp_path: Path) -> None:
    """As in the paper's experiment, the person lowers the arm past the normal range while the robot
    yields (transparent mode: evaluate's default protocol, PAPER_MODES)."""
    _shipped()
    from exoapp.detect.evaluate import evaluate

    r = evaluate([SCENARIOS / "excessive.toml"], sessions_dir=tmp_path, impedance=None, models=("diffusion",))
    assert r["scenarios"]["excessive"]["mode"] == "transparent"
    assert r["scenarios"]["excessive"]["diffusion"]["auc"] >= 0.95


def test_the_paper_protocol_runs_each_scenario_in_its_experiment_mode() -> None:
    from exoapp.detect.evaluate import paper_mode

    assert paper_mode([{"kind": "excessive"}]) == "transparent"
    assert paper_mode([{"kind": "tremor"}]) == "track"
    assert paper_mode([{"kind": "deviation"}, {"kind": "deviation"}]) == "track"
    with pytest.raises(ExoappError, match="need different modes"):
        paper_mode([{"kind": "tremor"}, {"kind": "excessive"}])


def test_run_warns_when_the_detector_runs_outside_its_training_modes(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from exoapp.cli import app

    cfg = tmp_path / "det.toml"
    cfg.write_text("[detector]\nenabled = true\n\n[recorder]\nrerun = false\n")
    base = ["run", "--duration", "1", "--quiet", "--config", str(cfg), "--sessions", str(tmp_path / "s")]
    hold = CliRunner().invoke(app, [*base, "--mode", "hold"])
    assert hold.exit_code == 0, hold.output
    assert "warning: the detector was trained on track and transparent sessions, not on hold" in hold.output
    transparent = CliRunner().invoke(app, [*base, "--mode", "transparent"])
    assert transparent.exit_code == 0, transparent.output
    assert "warning" not in transparent.output
