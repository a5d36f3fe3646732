"""What ``exoapp view`` opens: the layout (blueprint) stored in a session's ``recording.rrd``.

The recorder writes :func:`exoapp.sessions.recorder.default_blueprint` into every recording; this
reads it back, so a test (and ``exoapp view --layout``) can say what a newcomer will see.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

from rerun.chunk import RrdReader

from exoapp.errors import SessionError


@dataclass(frozen=True)
class View:
    kind: str  # rerun's view class: "3D", "TimeSeries", "TextLog", ...
    name: str
    origin: str


def _first(batch: object, suffix: str) -> str | None:
    names = [n for n in batch.schema.names if n.endswith(suffix)]  # type: ignore[attr-defined]
    if not names:
        return None
    v = batch.column(names[0]).to_pylist()  # type: ignore[attr-defined]
    while isinstance(v, list):
        if not v:
            return None
        v = v[0]
    return None if v is None else str(v)


def blueprint_views(rrd: Path) -> tuple[list[View], list[str]]:
    """The views of the recording's blueprint and the names of its containers (tabs, groups)."""
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*no footer.*")
            reader = RrdReader(rrd)
            stores = reader.blueprints()
            if not stores:
                raise SessionError(f"{rrd}: no layout (blueprint) in the recording")
            chunks = reader.stream(store=stores[0]).to_chunks()
    except (RuntimeError, ValueError, OSError) as e:
        raise SessionError(f"{rrd}: unreadable recording: {e}") from None
    views, containers = [], []
    for c in chunks:
        path = str(c.entity_path)
        rb = c.to_record_batch()
        if path.startswith("/view/") and path.count("/") == 2:
            kind = _first(rb, "class_identifier")
            if kind:
                views.append(View(kind, _first(rb, "display_name") or "", _first(rb, "space_origin") or ""))
        elif path.startswith("/container/"):
            name = _first(rb, "display_name")
            if name:
                containers.append(name)
    return sorted(views, key=lambda v: (v.kind, v.name)), sorted(containers)
