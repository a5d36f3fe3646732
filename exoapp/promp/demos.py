"""Healthy demonstrations of the raise-arm task, from the UE-ADL forward-reach trials.

A forward-reach trial ("F", docs/data.md) starts at rest with the hand near the body and ends with
the arm raised forward, shoulder flexed and elbow extended: the paper's "raising the upper limb to a
fixed point" with joints 1, 2 and 4. Each trial of the training participants
(:func:`exoapp.data.ueadl.split_participants`, seed 0: never a test participant) becomes one lift:
its task joints, resampled onto ``grid`` uniform phases of [0, 1]. The trials last about 1.2 s; the
task stretches every lift to ``passive.lift_s`` (3.5 s), a slow, therapeutic pace. Both sides are
used: the dataset's angles are anatomical, so a left-arm trial maps onto the right arm unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from exoapp.data import ueadl

Vec = NDArray[np.float64]


def raise_arm_demos(joints: Sequence[int], grid: int, task: str = "F", seed: int = 0) -> list[Vec]:
    """The lifts ((grid, len(joints)) rad each) of the training participants' trials of ``task``.

    Raises DataError when the dataset is missing (``ueadl.dataset_root``)."""
    root = ueadl.dataset_root()
    ids = sorted({p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("ADL")})
    split = ueadl.split_participants(ids, seed=seed)
    cols = [j - 1 for j in joints]
    out: list[Vec] = []
    for info in ueadl.list_trials(participants=list(split.train), tasks=[task]):
        tr = ueadl.load_trial(info.path, clip=True)
        z = (tr.t - tr.t[0]) / (tr.t[-1] - tr.t[0])
        zg = np.linspace(0.0, 1.0, grid)
        out.append(np.stack([np.interp(zg, z, tr.q[:, c]) for c in cols], axis=1))
    if not out:
        from exoapp.errors import DataError

        raise DataError(f"no UE-ADL trials of task {task!r} for the training participants")
    return out
