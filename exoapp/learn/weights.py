"""Model weights as safetensors, the architecture in their metadata, a model card beside them.

A weights file ``<stem>.safetensors`` holds only tensors (never pickle: a ``.pt`` file can run code
when loaded) and, in the safetensors header's metadata, ``exoapp_arch``: the JSON of the
architecture dict, whose ``kind`` names the model ("predictor", "cnn_lstm", "detector", ...). Two
cards sit beside it: ``<stem>.card.json`` (data, split, hyperparameters, metrics, seed, the exact
command) and ``<stem>.card.md``, the same for people.

Every file is written to a temporary name in the same folder and moved into place with
``os.replace``, so a crash never leaves half a file under the real name. Loading checks, in order:
the file exists, it is a readable safetensors file with our metadata, its kind is the expected
one, and (:func:`check_state`) its tensors have exactly the keys and shapes the model built from
``arch`` expects. Each failure is a :class:`~exoapp.errors.WeightsError` naming the file and what
to do.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from torch import nn

from exoapp.errors import ExoappError

ARCH_KEY = "exoapp_arch"


class WeightsError(ExoappError):
    """A weights file is missing, damaged, of another model or of another shape."""


def card_paths(path: Path | str) -> tuple[Path, Path]:
    """The JSON and Markdown model cards that belong to a weights file."""
    path = Path(path)
    stem = path.with_suffix("") if path.suffix == ".safetensors" else path
    return stem.with_name(stem.name + ".card.json"), stem.with_name(stem.name + ".card.md")


def _atomic_write(path: Path, write: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a shipped file is readable like any other
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _card_markdown(card: dict, arch: dict, path: Path) -> str:
    lines = [f"# Model card: {path.name}", "", f"- kind: `{arch.get('kind', '?')}`"]
    for key in ("command", "seed", "data", "split"):
        if key in card:
            val = card[key]
            if isinstance(val, (dict, list)):
                val = json.dumps(val)
            lines.append(f"- {key}: `{val}`" if key == "command" else f"- {key}: {val}")
    lines += ["", "## Architecture", "", "```json", json.dumps(arch, indent=2), "```"]
    if "hyperparameters" in card:
        lines += [
            "",
            "## Hyperparameters",
            "",
            "```json",
            json.dumps(card["hyperparameters"], indent=2),
            "```",
        ]
    if "metrics" in card:
        lines += ["", "## Metrics", "", "```json", json.dumps(card["metrics"], indent=2), "```"]
    extra = {
        k: v
        for k, v in card.items()
        if k not in {"command", "seed", "data", "split", "hyperparameters", "metrics"}
    }
    if extra:
        lines += ["", "## Other", "", "```json", json.dumps(extra, indent=2, default=str), "```"]
    return "\n".join(lines) + "\n"


def save_weights(path: Path | str, state_dict: dict[str, torch.Tensor], *, arch: dict, card: dict) -> None:
    """Write ``state_dict`` as safetensors with ``arch`` in the metadata, and both model cards."""
    from safetensors.torch import save_file

    path = Path(path)
    if "kind" not in arch:
        raise WeightsError(
            f"{path}: arch has no 'kind'", hint="the architecture dict must name the model kind"
        )
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in state_dict.items()}
    meta = {ARCH_KEY: json.dumps(arch, sort_keys=True)}
    _atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=meta))
    card = {"weights": path.name, "arch": arch, **card}
    jpath, mpath = card_paths(path)
    _atomic_write(jpath, lambda tmp: Path(tmp).write_text(json.dumps(card, indent=2, default=str) + "\n"))
    _atomic_write(mpath, lambda tmp: Path(tmp).write_text(_card_markdown(card, arch, path)))


def load_card(path: Path | str) -> dict | None:
    """The JSON model card beside a weights file, or None when there is none."""
    jpath, _ = card_paths(path)
    if not jpath.is_file():
        return None
    try:
        return json.loads(jpath.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise WeightsError(
            f"{jpath}: cannot read the model card: {e}", hint="retrain or restore the card"
        ) from None


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else "no detail"


def load_weights(path: Path | str, *, kind: str) -> tuple[dict[str, torch.Tensor], dict]:
    """The tensors and the architecture of a weights file of model ``kind``; WeightsError otherwise."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise WeightsError(
            f"{path}: weights file not found",
            hint=f"train one with `exoapp train {kind.replace('_', '-')}` or fix the path",
        )
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is not iterable)
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise WeightsError(
            f"{path}: not a readable safetensors file ({type(e).__name__}: {_first_line(e)})",
            hint="the file is damaged or of another format; retrain or restore it",
        ) from None
    if ARCH_KEY not in meta:
        raise WeightsError(
            f"{path}: safetensors file without exoapp architecture metadata",
            hint="it was not written by exoapp; train one with `exoapp train ...`",
        )
    try:
        arch = json.loads(meta[ARCH_KEY])
    except json.JSONDecodeError:
        raise WeightsError(
            f"{path}: the architecture metadata is not JSON", hint="retrain or restore the file"
        ) from None
    if not isinstance(arch, dict) or arch.get("kind") != kind:
        got = arch.get("kind") if isinstance(arch, dict) else None
        raise WeightsError(
            f"{path}: holds a {got!r} model, expected {kind!r}", hint=f"pass the {kind} weights file instead"
        )
    return tensors, arch


# What a model's constructor raises for an architecture field of the wrong type or value (a string
# where a width goes, a width of -1, NaN steps): torch and int() say it without naming the file.
ARCH_BUILD_ERRORS = (KeyError, TypeError, ValueError, RuntimeError, IndexError, AssertionError,
                     AttributeError, OverflowError, ZeroDivisionError)  # fmt: skip


@contextlib.contextmanager
def arch_errors(path: Path | str) -> Iterator[None]:
    """Around building a model from a file's architecture metadata: a failure is a WeightsError.

    Why: the metadata comes from a file the user passed (``--weights``, ``predictor=PATH``,
    ``[detector] weights``); a field edited or damaged by hand otherwise fails deep inside a
    constructor (tests/test_fuzz_loaders.py finds dozens of such places). Use as
    ``with arch_errors(path): net = Net(Arch.from_dict(arch))`` before :func:`check_state`.
    """
    try:
        yield
    except WeightsError:
        raise
    except ARCH_BUILD_ERRORS as e:
        raise WeightsError(
            f"{path}: the architecture in its metadata does not build a model ({type(e).__name__}: "
            f"{_first_line(e)})",
            hint="the file was edited or written by another version; retrain or restore it",
        ) from None


def check_state(model: nn.Module, tensors: dict[str, torch.Tensor], path: Path | str) -> None:
    """Load ``tensors`` into ``model`` strictly; WeightsError listing missing/unexpected/misshapen keys."""
    want = model.state_dict()
    missing = sorted(set(want) - set(tensors))
    extra = sorted(set(tensors) - set(want))
    shapes = [k for k in want if k in tensors and tuple(want[k].shape) != tuple(tensors[k].shape)]
    if missing or extra or shapes:
        parts = []
        if missing:
            parts.append(f"missing {missing[:3]}{'...' if len(missing) > 3 else ''}")
        if extra:
            parts.append(f"unexpected {extra[:3]}{'...' if len(extra) > 3 else ''}")
        if shapes:
            k = shapes[0]
            parts.append(f"{k} is {tuple(tensors[k].shape)}, the architecture needs {tuple(want[k].shape)}")
        raise WeightsError(
            f"{path}: tensors do not match the architecture in its metadata: {'; '.join(parts)}",
            hint="the file was edited or written by another version; retrain it",
        )
    model.load_state_dict(tensors, strict=True)
