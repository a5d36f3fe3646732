"""Shared training machinery: the fit loop, torchrun/gloo with 2 processes, safetensors weights."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
from torch import nn  # noqa: E402
from torch.utils.data import TensorDataset  # noqa: E402

from exoapp.learn.distributed import DistInfo, init_distributed, wrap_model  # noqa: E402
from exoapp.learn.trainer import fit  # noqa: E402
from exoapp.learn.weights import WeightsError, card_paths, check_state, load_weights, save_weights  # noqa: E402

torch.set_num_threads(1)
SINGLE = DistInfo(0, 1, 0, torch.device("cpu"), True)


def _regression(seed: int = 0) -> TensorDataset:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(200, 3, generator=g)
    return TensorDataset(x, x @ torch.tensor([1.0, -2.0, 0.5]) + 0.3)


def _mse(net: nn.Module, batch: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    x, y = batch
    return (net(x).squeeze(-1) - y).pow(2).mean()


def _train_once(seed: int) -> tuple[list[dict], dict[str, torch.Tensor]]:
    torch.manual_seed(seed)
    net = nn.Linear(3, 1)
    hist = fit(
        net, _mse, _regression(), epochs=4, batch_size=32, lr=0.05, seed=seed, info=SINGLE, val=_regression(1)
    )
    return hist, {k: v.clone() for k, v in net.state_dict().items()}


def test_fit_learns_and_is_deterministic() -> None:
    h1, w1 = _train_once(3)
    h2, w2 = _train_once(3)
    h3, _ = _train_once(4)
    assert [h["epoch"] for h in h1] == [1, 2, 3, 4]
    assert h1 == h2 and all(torch.equal(w1[k], w2[k]) for k in w1)
    assert h1 != h3
    assert h1[-1]["train_loss"] < 0.3 * h1[0]["train_loss"]
    assert h1[-1]["val_loss"] is not None and h1[-1]["val_loss"] < h1[0]["val_loss"]


def test_single_process_without_torchrun_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    info = init_distributed()
    assert (info.rank, info.world_size, info.is_main) == (0, 1, True)
    net = nn.Linear(2, 2)
    assert wrap_model(net, info) is net


def _tiny_npz_data(folder: Path) -> Path:
    """Four recordings (four groups, so an 8:2:1 split exists) of smooth motion."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(4):
        t = np.arange(300) / 100.0
        f = rng.uniform(0.3, 1.0, 5)
        q = 0.3 * np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 6, 5))
        np.savez(folder / f"person{i}.npz", t=t, q=q)
    return folder


def test_torchrun_two_processes_gloo(tmp_path: Path) -> None:
    """`torchrun --nproc-per-node 2 --no-python exoapp train predictor` trains with DDP over gloo."""
    exe = shutil.which("exoapp")
    torchrun = shutil.which("torchrun")
    if exe is None or torchrun is None:
        pytest.skip("the exoapp / torchrun entry points are not installed in this environment")
    data = _tiny_npz_data(tmp_path / "data")
    out = tmp_path / "w" / "p.safetensors"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [torchrun, "--nproc-per-node", "2", "--master-port", str(29500 + os.getpid() % 1000), "--no-python",
           exe, "train", "predictor", "--data", str(data), "--out", str(out), "--epochs", "1",
           "--batch-size", "64", "--d-model", "16", "--layers", "1", "--gru-hidden", "8"]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env, check=False)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    card = json.loads(card_paths(out)[0].read_text())
    assert card["world_size"] == 2
    assert card["split"]["train"] and not set(card["split"]["train"]) & set(card["split"]["validation"])
    tensors, arch = load_weights(out, kind="predictor")
    assert arch["d_model"] == 16 and all(torch.isfinite(t).all() for t in tensors.values())
    assert "wrote" in r.stdout  # rank 0 reports, once
    assert r.stdout.count("wrote") == 1


# --- weights ---------------------------------------------------------------------------------


def _saved(tmp_path: Path) -> Path:
    p = tmp_path / "m.safetensors"
    save_weights(
        p, nn.Linear(3, 2).state_dict(), arch={"kind": "toy", "n": 3}, card={"seed": 1, "command": "x"}
    )
    return p


def test_save_and_load_roundtrip(tmp_path: Path) -> None:
    p = _saved(tmp_path)
    jcard, mcard = card_paths(p)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["m.card.json", "m.card.md", "m.safetensors"]
    assert json.loads(jcard.read_text())["seed"] == 1 and "toy" in mcard.read_text()
    tensors, arch = load_weights(p, kind="toy")
    assert arch == {"kind": "toy", "n": 3}
    check_state(nn.Linear(3, 2), tensors, p)
    raw = p.read_bytes()  # safetensors: an 8-byte little-endian header length, then a JSON header
    header = json.loads(raw[8 : 8 + int.from_bytes(raw[:8], "little")])
    assert json.loads(header["__metadata__"]["exoapp_arch"]) == arch


def _listing(folder: Path) -> dict[str, bytes]:
    return {x.name: x.read_bytes() for x in folder.iterdir()}


@pytest.mark.parametrize(
    "case", ["missing", "corrupt", "not_exoapp", "wrong_kind", "wrong_shape", "wrong_keys"]
)
def test_weight_file_errors_are_clear_and_write_nothing(tmp_path: Path, case: str) -> None:
    p = _saved(tmp_path)
    if case == "missing":
        p = tmp_path / "absent.safetensors"
    elif case == "corrupt":
        p.write_bytes(b"\x00" * 7 + b"definitely not safetensors")
    elif case == "not_exoapp":
        from safetensors.torch import save_file

        save_file({"w": torch.zeros(2)}, str(p))
    before = _listing(tmp_path)
    with pytest.raises(WeightsError) as err:
        tensors, _ = load_weights(p, kind="other" if case == "wrong_kind" else "toy")
        model = nn.Linear(4, 2) if case == "wrong_shape" else nn.Sequential(nn.Linear(3, 2))
        check_state(model, tensors, p)
    msg = str(err.value)
    assert str(p) in msg and "\n" not in msg and err.value.hint
    expect = {"missing": "not found", "corrupt": "not a readable safetensors", "not_exoapp": "metadata",
              "wrong_kind": "expected 'other'", "wrong_shape": "(2, 3)", "wrong_keys": "missing"}  # fmt: skip
    assert expect[case] in msg
    assert _listing(tmp_path) == before


def test_cli_prints_weights_error_without_traceback(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from exoapp.cli import app

    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"junk")
    r = CliRunner().invoke(app, ["eval", "predictor", "--task", "circular", "--weights", str(bad)])
    assert r.exit_code == 2
    assert "Traceback" not in r.output and "not a readable safetensors" in r.output
    assert sys.modules.get("exoapp.learn.weights") is not None
