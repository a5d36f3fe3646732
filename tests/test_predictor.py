"""Intention predictors (issue 6): windows and splits, the Predictor interface, metrics, the shipped
weights reproducing their model card, and the targets measured on the validation participants."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from exoapp.errors import DataError, ExoappError  # noqa: E402
from exoapp.eval.predictor import metrics  # noqa: E402
from exoapp.predict import ForwardIntegration, IntentionPredictor, Predictor  # noqa: E402
from exoapp.predict.cnn_lstm import CnnLstmArch, CnnLstmNet, CnnLstmPredictor  # noqa: E402
from exoapp.predict.diffusion import (  # noqa: E402
    X0_CLIP,
    DiffusionArch,
    DiffusionNet,
    InferenceDenoiser,
    InferenceEncoder,
    ddim_timesteps,
)
from exoapp.predict.kernels import ddim_update  # noqa: E402
from exoapp.predict.windows import (  # noqa: E402
    TASKS,
    Recording,
    cut,
    load_windows,
    split_of,
    split_windows,
    synthetic_windows,
    windows_of,
)

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "weights" / "predictor.safetensors"
CNN_WEIGHTS = ROOT / "weights" / "cnn_lstm.safetensors"


def ueadl_root() -> Path:
    from exoapp.data.ueadl import dataset_root

    try:
        return dataset_root()
    except DataError as e:
        pytest.skip(f"UE-ADL dataset absent: {e}")


def _past(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.radians([-10.0, 30.0, 0.0, 45.0, 0.0]) + np.cumsum(rng.normal(0, 0.004, (6, 5)), axis=0)


# --- windows ---------------------------------------------------------------------------------


def test_cut_windows_are_consecutive_samples() -> None:
    q = np.arange(20 * 5, dtype=float).reshape(20, 5)
    past, future = cut(q, 6, 7)
    assert past.shape == (8, 6, 5) and future.shape == (8, 7, 5)
    np.testing.assert_array_equal(past[3], q[3:9])
    np.testing.assert_array_equal(future[3], q[9:16])
    assert cut(q[:12], 6, 7)[0].shape[0] == 0  # too short for one window


def test_windows_never_straddle_recordings_or_cross_splits() -> None:
    recs = [Recording(np.full((30, 5), float(i)), f"p{i}", "x") for i in range(6)]
    w = windows_of(recs)
    # every window comes from one recording: constant within the window, equal to its group's value
    vals = np.concatenate([w.past, w.future], axis=1)
    assert np.all(vals == vals[:, :1, :1])
    assert all(vals[k, 0, 0] == float(w.group[k][1:]) for k in range(len(w)))
    parts = split_windows(w, split_of(w))
    groups = [set(parts[n].group.tolist()) for n in ("train", "test", "validation")]
    assert all(groups) and not (groups[0] & groups[1] or groups[0] & groups[2] or groups[1] & groups[2])
    assert sum(len(p) for p in parts.values()) == len(w)


def test_ueadl_split_is_by_participant() -> None:
    w = load_windows(ueadl_root())
    parts = split_windows(w, split_of(w))
    seen = {n: set(p.group.tolist()) for n, p in parts.items()}
    assert seen["train"] and seen["test"] and seen["validation"]
    assert not (
        seen["train"] & seen["test"]
        or seen["train"] & seen["validation"]
        or seen["test"] & seen["validation"]
    )
    assert len(seen["train"]) == 8 and len(seen["test"]) + len(seen["validation"]) == 4  # 8:2:1 of 12


def test_npz_at_another_rate_is_resampled(tmp_path: Path) -> None:
    t = np.arange(0, 2.0, 1 / 250.0)
    q = np.column_stack([np.sin(t + j) for j in range(5)])
    np.savez(tmp_path / "a.npz", t=t, q=q)
    w = load_windows(tmp_path / "a.npz", rate_hz=100.0)
    assert len(w) == 200 - 13 + 1
    np.testing.assert_allclose(w.past[0, :, 0], np.sin(np.arange(6) / 100.0), atol=1e-6)
    with pytest.raises(DataError):
        load_windows(tmp_path / "missing.npz")


def test_synthetic_tasks_have_windows() -> None:
    for task in TASKS:
        w = synthetic_windows(task, duration_s=2.0)
        assert len(w) == 200 - 12 and np.all(np.isfinite(w.past))
    with pytest.raises(ExoappError):
        synthetic_windows("juggling")


# --- the Predictor interface ---------------------------------------------------------------


def _small_diffusion() -> IntentionPredictor:
    torch.manual_seed(0)
    net = DiffusionNet(DiffusionArch(d_model=16, n_layers=1, gru_hidden=8, ffn=32))
    return IntentionPredictor(net, samples=32, ddim_steps=3, seed=5)


def _small_cnn() -> CnnLstmPredictor:
    torch.manual_seed(0)
    return CnnLstmPredictor(CnnLstmNet(CnnLstmArch(channels=4, hidden=8)))


@pytest.mark.parametrize("make", [_small_diffusion, _small_cnn, ForwardIntegration])
def test_predict_shapes_and_positive_std(make) -> None:
    p = make()
    assert isinstance(p, Predictor)
    assert (p.n_past, p.horizon, p.rate_hz) == (6, 7, 100.0)
    past = _past()
    keep = past.copy()
    mean, std = p.predict(past)
    assert mean.shape == (7, 5) and std.shape == (7, 5)
    assert np.all(np.isfinite(mean)) and np.all(std > 0)
    np.testing.assert_array_equal(past, keep)
    with pytest.raises(ValueError):
        p.predict(past[:4])


def test_diffusion_is_reproducible_with_a_seed() -> None:
    a, b = _small_diffusion(), _small_diffusion()
    ma, sa = a.predict(_past())
    mb, sb = b.predict(_past())
    np.testing.assert_array_equal(ma, mb)
    np.testing.assert_array_equal(sa, sb)
    mc, _ = a.predict(_past())  # the generator moves on: a new draw
    assert not np.array_equal(ma, mc)
    a.reseed()
    np.testing.assert_array_equal(a.predict(_past())[0], ma)


@pytest.mark.parametrize("arch", [DiffusionArch(), DiffusionArch(d_model=16, n_layers=3, n_heads=2, ffn=24)])
def test_inference_denoiser_matches_the_module(arch: DiffusionArch) -> None:
    """Sampling's denoiser is the trained module's transformer, operation for operation: on random
    weights (the layer norms' too) and inputs of several batch sizes, and after the weights change
    in place, as an optimizer step changes them."""
    torch.manual_seed(1)
    net = DiffusionNet(arch).eval()
    with torch.no_grad():
        for prm in net.parameters():
            prm.add_(torch.randn_like(prm) * 0.3)
    fast = InferenceDenoiser(net)
    with torch.inference_mode():
        for B in (1, 32, 96):
            x, cond = torch.randn(B, arch.horizon, 5), torch.randn(B, arch.d_model)
            want = net.denoise(x, cond)
            assert want.abs().max() > 0.1  # not a trivially small output
            torch.testing.assert_close(fast(x, cond), want, rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        net.denoiser.layers[-1].linear2.weight.mul_(2.0)
    with torch.inference_mode():
        torch.testing.assert_close(fast(x, cond), net.denoise(x, cond), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("arch", [DiffusionArch(), DiffusionArch(gru_hidden=24, d_model=16)])
def test_inference_encoder_matches_the_module(arch: DiffusionArch) -> None:
    """Sampling's context encoder is the module's GRU and projection: random weights and
    histories, several batch sizes, and after the GRU's weights change in place."""
    torch.manual_seed(2)
    net = DiffusionNet(arch).eval()
    with torch.no_grad():
        for prm in net.encoder.parameters():
            prm.add_(torch.randn_like(prm) * 0.3)
    fast = InferenceEncoder(net)
    with torch.inference_mode():
        for B in (1, 7, 64):
            feats = torch.randn(B, arch.n_past - 1, 10) * 2.0
            want = net.encode(feats)
            assert want.abs().max() > 0.1
            torch.testing.assert_close(fast(feats), want, rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        net.encoder.weight_hh_l0.mul_(-1.5)
    with torch.inference_mode():
        torch.testing.assert_close(fast(feats), net.encode(feats), rtol=1e-5, atol=1e-5)


def test_ddim_update_is_the_ddim_step() -> None:
    """The compiled DDIM step against eqs. of DDIM (η = 0) written out in torch, x̂₀'s clip and
    the last step (ᾱ_prev = 1, where x becomes x̂₀) included."""
    gen = torch.Generator().manual_seed(3)
    for a, ap in ((0.02, 0.3), (0.3, 0.8), (0.8, 1.0), (1e-4, 0.05)):
        x = torch.randn(4000, generator=gen) * 3
        eps = torch.randn(4000, generator=gen)
        x0 = ((x - (1 - a) ** 0.5 * eps) / a**0.5).clamp(-X0_CLIP, X0_CLIP)
        want = x0 if ap >= 1.0 else ap**0.5 * x0 + (1 - ap) ** 0.5 * (x - a**0.5 * x0) / (1 - a) ** 0.5
        got = x.clone()
        ddim_update(got.numpy(), eps.numpy(), a, ap, X0_CLIP)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        if a == 1e-4:
            assert (x0.abs() == X0_CLIP).any()  # the clip was exercised
    # A NaN from the network stays NaN: the clip must not turn it into a value inside the range.
    x = torch.tensor([float("nan"), 0.5])
    ddim_update(x.numpy(), torch.tensor([0.0, float("nan")]).numpy(), 0.3, 0.8, X0_CLIP)
    assert torch.isnan(x).all()


def test_shipped_predictor_samples_with_the_inference_modules() -> None:
    pred = IntentionPredictor.load(WEIGHTS)
    assert isinstance(pred.sampler.denoise, InferenceDenoiser)
    assert isinstance(pred.sampler.encode, InferenceEncoder)
    mean, std = pred.predict(_past())
    pred.reseed()
    pred.sampler.denoise = pred.net.denoise  # the module's own transformer
    pred.sampler.encode = pred.net.encode  # and GRU
    m2, s2 = pred.predict(_past())
    np.testing.assert_allclose(mean, m2, atol=1e-6)
    np.testing.assert_allclose(std, s2, atol=1e-6)


def test_ddim_timesteps() -> None:
    assert ddim_timesteps(100, 5) == [100, 75, 50, 26, 1]
    assert ddim_timesteps(100, 1) == [100]
    with pytest.raises(ExoappError):
        ddim_timesteps(100, 0)


# --- metrics -------------------------------------------------------------------------------


def test_metrics_by_hand() -> None:
    fut = np.zeros((2, 7, 5))
    mean = np.zeros((2, 7, 5))
    mean[:, :, 1] = np.radians(3.0)  # 3° on joint 2 and 4° on joint 4 -> 5° in their plane
    mean[:, :, 3] = np.radians(4.0)
    mean[0, -1, 0] = np.radians(10.0)  # joint 1 counts for MAE/RMSE, not for FDE/ADE
    std = np.full((2, 7, 5), np.radians(1.0))
    m = metrics(mean, std, fut)
    assert m["fde_deg"] == pytest.approx(5.0) and m["ade_deg"] == pytest.approx(5.0)
    assert m["mae_deg"] == pytest.approx((2 * 7 * 7 + 10) / 70)
    rmse_j = [np.sqrt(100 / 14), 3, 0, 4, 0]
    assert m["rmse_deg"] == pytest.approx(np.mean(rmse_j))
    # joints 1, 3, 5 inside ±2°, joints 2 and 4 outside; the joint-1 outlier only at the last step
    assert m["coverage_2sigma"][:6] == [0.6] * 6 and m["coverage_2sigma"][6] == pytest.approx(0.5)
    assert m["n_windows"] == 2


# --- the shipped weights -------------------------------------------------------------------


def _shipped() -> tuple[IntentionPredictor, CnnLstmPredictor]:
    if not WEIGHTS.is_file() or not CNN_WEIGHTS.is_file():
        pytest.skip("weights/predictor.safetensors or weights/cnn_lstm.safetensors not shipped")
    return IntentionPredictor.load(WEIGHTS), CnnLstmPredictor.load(CNN_WEIGHTS)


def _validation(card: dict):
    from exoapp.data.ueadl import Split

    w = load_windows(ueadl_root())
    sp = card["split"]
    split = Split(tuple(sp["train"]), tuple(sp["test"]), tuple(sp["validation"]))
    assert split == split_of(w, seed=card["split_seed"])  # the card's split is the one recomputed
    return split_windows(w, split)["validation"]


def test_shipped_weights_are_small_and_carded() -> None:
    diff, cnn = _shipped()
    for p in (WEIGHTS, CNN_WEIGHTS):
        assert p.stat().st_size < 2_000_000
    for pred in (diff, cnn):
        card = pred.card
        assert card is not None and card["command"].split()[:3] == [
            "exoapp",
            "train",
            card["arch"]["kind"].replace("_", "-"),
        ]
        assert {"data", "split", "hyperparameters", "metrics", "seed"} <= set(card)


@pytest.mark.parametrize("which", ["diffusion", "cnn_lstm"])
def test_shipped_weights_reproduce_card_metrics_on_a_subset(which: str) -> None:
    from exoapp.predict.training import CARD_SUBSET_STRIDE

    diff, cnn = _shipped()
    pred = diff if which == "diffusion" else cnn
    card = pred.card
    assert card is not None
    val = _validation(card)
    sub = val.subset(np.arange(0, len(val), CARD_SUBSET_STRIDE))
    m, s = pred.predict_many(sub.past)
    got = metrics(m, s, sub.future)
    want = card["metrics"][f"validation_every_{CARD_SUBSET_STRIDE}th"]
    for k in ("fde_deg", "ade_deg", "mae_deg", "rmse_deg"):
        assert got[k] == pytest.approx(want[k], rel=1e-4), k
    assert got["n_windows"] == want["n_windows"]
    np.testing.assert_allclose(got["coverage_2sigma"], want["coverage_2sigma"], atol=2e-3)


def test_card_targets_on_validation_participants() -> None:
    """Must show: diffusion ADE and FDE >= 40 % below forward integration's, below the CNN-LSTM on
    all four metrics, 85-99 % inside ±2σ at every step (the card's full-validation figures, which
    the subset test above shows the weights reproduce; forward integration recomputed here)."""
    diff, cnn = _shipped()
    assert diff.card is not None and cnn.card is not None
    d = diff.card["metrics"]["validation"]
    c = cnn.card["metrics"]["validation"]
    val = _validation(diff.card)
    m, s = ForwardIntegration().predict_many(val.past)
    f = metrics(m, s, val.future)
    assert d["n_windows"] == c["n_windows"] == f["n_windows"] == len(val)
    assert d["ade_deg"] <= 0.6 * f["ade_deg"] and d["fde_deg"] <= 0.6 * f["fde_deg"]
    for k in ("fde_deg", "ade_deg", "mae_deg", "rmse_deg"):
        assert d[k] < c[k], k
    assert all(0.85 <= x <= 0.99 for x in d["coverage_2sigma"]), d["coverage_2sigma"]


def test_eval_cli_json_on_a_synthetic_task() -> None:
    _shipped()
    from typer.testing import CliRunner

    from exoapp.cli import app

    r = CliRunner().invoke(app, ["eval", "predictor", "--task", "circular", "--stride", "40", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    for k in ("diffusion", "forward_integration", "cnn_lstm"):
        assert {"fde_deg", "ade_deg", "mae_deg", "rmse_deg", "n_windows", "coverage_2sigma"} <= set(out[k])
        assert out[k]["n_windows"] == out["windows"]["n_windows"] > 100
        assert len(out[k]["coverage_2sigma"]) == 7


def test_bench_predict_reports_latency() -> None:
    _shipped()
    from exoapp.predict.diffusion import bench_predict

    r = bench_predict(n=30)
    assert r["samples"] >= 32 and r["threads"] == 1 and r["ddim_steps"] >= 1
    assert 0 < r["p50_us"] <= r["p99_us"]
    # one thread's CPU time cannot exceed the wall time by more than clock granularity
    assert 0 < r["cpu_p99_us"] <= 1.05 * r["p99_us"] + 50.0
    missing = bench_predict(n=5, path=ROOT / "weights" / "absent.safetensors")
    assert missing["p99_us"] is None and "absent.safetensors" in missing["note"]


@pytest.mark.parametrize("task", TASKS)
def test_diffusion_best_on_every_metric_on_synthetic_tasks(task: str) -> None:
    """Must show (Table 6): on each synthetic task, never seen in training, the diffusion predictor
    is best on all four metrics (every 20th window; docs/predictor.md has the full runs)."""
    _shipped()
    from exoapp.eval.predictor import METRICS, EvalOptions, evaluate

    r = evaluate(EvalOptions(task=task, stride=20))
    for k in METRICS:
        assert r["diffusion"][k] < min(r["forward_integration"][k], r["cnn_lstm"][k]), (task, k, r)
