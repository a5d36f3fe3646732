"""The versions of exoapp and of the libraries whose arithmetic its figures depend on.

A session's ``meta.json`` and ``summary.json``, the bench's record and ``exoapp eval passive``'s
result carry them, because a figure can move with a dependency's release while exoapp's code
stays the same: piqp 0.7.0 solves the refinement QP's plans to within 4e-10 degrees of 0.6.4,
and a 40-repetition individualization (docs/passive.md) amplifies that into different figures.
"""

from __future__ import annotations

from importlib import metadata

# (module to import, distribution on the package index): `exoapp doctor` imports each one.
DEPENDENCIES: tuple[tuple[str, str], ...] = (
    ("numpy", "numpy"),
    ("scipy", "scipy"),
    ("torch", "torch"),
    ("pybullet", "pybullet"),
    ("pinocchio", "pin"),
    ("piqp", "piqp"),
    ("numba", "numba"),
    ("can", "python-can"),
    ("rerun", "rerun-sdk"),
    ("typer", "typer"),
    ("pyarrow", "pyarrow"),
    ("safetensors", "safetensors"),
    ("cantools", "cantools"),
)


def package_versions() -> dict[str, str | None]:
    """Installed versions of exoapp and of :data:`DEPENDENCIES` (None for one not installed),
    from the installed distributions' metadata: nothing is imported."""
    out: dict[str, str | None] = {}
    for dist in ("exoapp", *(d for _, d in DEPENDENCIES)):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out
