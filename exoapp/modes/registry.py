"""Mode discovery through the ``exoapp.modes`` entry-point group.

Only the selected mode is imported; a broken plugin fails loudly when selected and is listed with
its reason by ``exoapp modes`` instead of crashing the listing.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points

from exoapp.errors import ModeError
from exoapp.modes.base import Mode

GROUP = "exoapp.modes"


@dataclass(frozen=True)
class ModeInfo:
    name: str
    target: str  # module:attr
    distribution: str
    summary: str = ""
    error: str = ""  # why it failed to load; empty if fine


def _entry_points() -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def load_mode(name: str) -> type[Mode]:
    """Import and return the mode class registered under ``name``."""
    eps = _entry_points()
    if name not in eps:
        known = ", ".join(sorted(eps)) or "none"
        raise ModeError(f"no mode named {name!r}", hint=f"installed modes: {known}; see `exoapp modes`")
    ep = eps[name]
    try:
        cls = ep.load()
    except Exception as e:  # a plugin can fail in any way on import; report it, don't hide it
        raise ModeError(
            f"mode {name!r} ({ep.value}) failed to load: {type(e).__name__}: {e}",
            hint="reinstall the plugin or run `exoapp modes` for details",
        ) from e
    if not (isinstance(cls, type) and issubclass(cls, Mode)):
        raise ModeError(f"mode {name!r} ({ep.value}) is not an exoapp.modes.base.Mode subclass")
    return cls


def discover() -> list[ModeInfo]:
    """Every registered mode, each loaded to check it; broken ones carry their error."""
    out = []
    for name, ep in sorted(_entry_points().items()):
        dist = ep.dist.name if ep.dist is not None else "?"
        try:
            cls = load_mode(name)
            out.append(ModeInfo(name, ep.value, dist, cls.summary))
        except ModeError as e:
            out.append(ModeInfo(name, ep.value, dist, error=e.message))
    return out
