"""UE-ADL loader: column mapping, malformed files, npz, resampling, participant splits."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from exoapp.data import ueadl
from exoapp.errors import DataError

HEADER = (
    "Finger Velocity,Scap_X,Scap_Y,Scap_Z,Shoulder horiz abd-adduction,"
    "Shoulder flexion-extension,Shoulder internal-external rotation,elbow flexion-extension,"
    "forearm pronation-supination,wrist flexion-extension,wrist radial-ulnar deviation"
)
ANGLE_COLS = slice(4, 9)


def write_csv(path: Path, rows: list[list[float]] | list[str], header: str = HEADER) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [header] + [r if isinstance(r, str) else ",".join(f"{x:.6f}" for x in r) for r in rows]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def rows(n: int, seed: int = 0) -> list[list[float]]:
    rng = np.random.default_rng(seed)
    a = rng.uniform(-20, 20, (n, 11))
    a[:, 7] = rng.uniform(10, 90, n)  # elbow
    return np.round(a, 6).tolist()  # as written to the CSV


def test_mapping_signs_and_offsets(tmp_path: Path) -> None:
    data = rows(50)
    tr = ueadl.load_trial(write_csv(tmp_path / "ADL001FR1angles.csv", data))
    raw = np.array(data)[:, ANGLE_COLS]
    for m in ueadl.JOINT_MAP:
        col = ueadl.COLUMNS.index(m.column)
        expect = np.radians(m.sign * raw[:, col] + m.offset_deg)
        np.testing.assert_allclose(tr.q[:, m.joint - 1], expect, atol=1e-12)
    np.testing.assert_allclose(tr.t, np.arange(50) / 100.0)
    assert tr.info is not None and (tr.info.participant, tr.info.task, tr.info.side) == (
        "ADL001",
        "F",
        "R",
    )
    # Left-side files use the same (anatomical) map: the angles mean the same on both sides.
    left = ueadl.load_trial(write_csv(tmp_path / "ADL001FL1angles.csv", data))
    np.testing.assert_array_equal(left.q, tr.q)


def test_participant_sign_fix(tmp_path: Path) -> None:
    data = rows(20)
    normal = ueadl.load_trial(write_csv(tmp_path / "a" / "ADL001DR1angles.csv", data))
    fixed = ueadl.load_trial(write_csv(tmp_path / "b" / "ADL009DR1angles.csv", data))
    raw = np.array(data)[:, ANGLE_COLS]
    # ADL009's flexion (joint 2) and forearm (joint 5) columns are negated before the map.
    np.testing.assert_allclose(fixed.q[:, 1], np.radians(-raw[:, 1] + 40.0))
    np.testing.assert_allclose(fixed.q[:, 4], np.radians(raw[:, 4] - 5.0))
    np.testing.assert_array_equal(fixed.q[:, [0, 2, 3]], normal.q[:, [0, 2, 3]])


def test_outside_mask_and_clip(tmp_path: Path) -> None:
    data = rows(10)
    data[3][7] = 140.0  # elbow beyond Table 3's 120
    data[5][4] = -100.0  # abduction beyond -90
    path = write_csv(tmp_path / "ADL002CR1angles.csv", data)
    tr = ueadl.load_trial(path)
    assert tr.outside[3, 3] and tr.outside[5, 0]
    assert tr.outside.sum() == 2
    assert not tr.in_range[3] and tr.in_range[0]
    assert math.isclose(tr.q[3, 3], math.radians(140.0))
    clipped = ueadl.load_trial(path, clip=True)
    assert clipped.clipped and math.isclose(clipped.q[3, 3], math.radians(120.0))
    assert math.isclose(clipped.q[5, 0], math.radians(-90.0))
    np.testing.assert_array_equal(clipped.outside, tr.outside)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("", "empty file"),
        (HEADER + "\n", "no data rows"),
        (
            HEADER.replace("elbow flexion-extension,", "") + "\n" + ",".join(["1"] * 10),
            "missing column.*elbow flexion-extension",
        ),
        (
            HEADER + "\n" + ",".join(["1"] * 11) + "\n" + ",".join(["1"] * 7 + ["abc"] + ["1"] * 3),
            "line 3, column 'elbow flexion-extension': not a number: 'abc'",
        ),
        (
            HEADER + "\n" + ",".join(["1"] * 5 + ["nan"] + ["1"] * 5),
            "line 2, column 'Shoulder flexion-extension'.*not finite",
        ),
        (HEADER + "\n" + ",".join(["1"] * 9), "line 2: 9 cells, header has 11"),
        (
            HEADER + "\n" + ",".join(["1"] * 8 + [""] + ["1"] * 2),
            "line 2, column 'forearm pronation-supination': not a number",
        ),
    ],
)
def test_malformed_csv(tmp_path: Path, content: str, match: str) -> None:
    path = tmp_path / "ADL001FR1angles.csv"
    path.write_text(content, encoding="utf-8")
    with pytest.raises(DataError, match=match) as e:
        ueadl.load_trial(path)
    assert str(path) in str(e.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not found"):
        ueadl.load_trial(tmp_path / "nope.csv")


def test_parse_name_and_list_trials(tmp_path: Path) -> None:
    for name in ("ADL001FR1", "ADL001FL2", "ADL001CR1", "ADL002AR3", "ADL002DL6", "ADL003FR1"):
        write_csv(tmp_path / name[:6] / f"{name}angles.csv", rows(3))
    (tmp_path / "ADL001" / "notes.csv").write_text("x", encoding="utf-8")
    (tmp_path / "ADL001" / "ADL01FR1angles.csv").write_text("x", encoding="utf-8")
    infos = ueadl.list_trials(tmp_path)
    assert [i.path.name[:9] for i in infos] == [
        "ADL001FL2",
        "ADL001FR1",
        "ADL001CR1",
        "ADL002AR3",
        "ADL002DL6",
        "ADL003FR1",
    ]
    assert infos[4].trial == 6 and infos[4].task_name == "drinking"
    assert [i.participant for i in ueadl.list_trials(tmp_path, participants=[2, "ADL003"])] == [
        "ADL002",
        "ADL002",
        "ADL003",
    ]
    assert len(ueadl.list_trials(tmp_path, tasks=["F"], sides=["R"])) == 2
    with pytest.raises(DataError, match="unknown task"):
        ueadl.list_trials(tmp_path, tasks=["X"])
    with pytest.raises(DataError, match="not a UE-ADL trial name"):
        ueadl.parse_name("ADL001FR1.csv")


def test_load_npz(tmp_path: Path) -> None:
    t = np.linspace(0, 1, 11)
    q = np.zeros((11, 5))
    q[:, 3] = np.linspace(0, 2.5, 11)  # elbow to 143 deg: outside
    np.savez(tmp_path / "ok.npz", t=t, q=q)
    tr = ueadl.load_npz(tmp_path / "ok.npz")
    np.testing.assert_array_equal(tr.t, t)
    assert tr.outside[-1, 3] and not tr.outside[0].any()
    assert ueadl.load_npz(tmp_path / "ok.npz", clip=True).q[:, 3].max() == pytest.approx(math.radians(120))
    bad = {
        "missing.npz": ({"t": t}, "missing array.*q"),
        "shape.npz": ({"t": t, "q": q[:, :4]}, r"q must have shape \(11, 5\)"),
        "nan.npz": (
            {"t": t, "q": np.where(np.arange(55).reshape(11, 5) == 17, np.nan, q)},
            r"q\[3, 2\] \(joint 3\) is not finite",
        ),
        "order.npz": ({"t": t[::-1], "q": q}, "not strictly increasing"),
    }
    for name, (arrays, match) in bad.items():
        np.savez(tmp_path / name, **arrays)
        with pytest.raises(DataError, match=match):
            ueadl.load_npz(tmp_path / name)


def test_resample() -> None:
    t = np.arange(0, 2.0001, 0.01)
    q = np.stack([np.sin(2 * np.pi * 0.5 * t + k) for k in range(5)], axis=1)
    t2, q2 = ueadl.resample(t, q, 250.0)
    assert t2[0] == 0.0 and t2[-1] == pytest.approx(2.0)
    np.testing.assert_allclose(np.diff(t2), 1 / 250.0)
    expect = np.stack([np.sin(2 * np.pi * 0.5 * t2 + k) for k in range(5)], axis=1)
    np.testing.assert_allclose(q2, expect, atol=1e-6)
    t3, _ = ueadl.resample(t, q, 20.0)
    assert len(t3) == 41
    with pytest.raises(DataError):
        ueadl.resample(t, q, 0.0)


def test_split_by_participant() -> None:
    ids = [f"ADL{i:03d}" for i in range(1, 13)]
    s = ueadl.split_participants(ids, seed=3)
    assert (len(s.train), len(s.test), len(s.validation)) == (8, 3, 1)
    parts = [set(s.train), set(s.test), set(s.validation)]
    assert set.union(*parts) == set(ids)
    assert all(not (a & b) for i, a in enumerate(parts) for b in parts[i + 1 :])
    # Deterministic, and independent of the ids' order and spelling.
    assert ueadl.split_participants(list(reversed(range(1, 13))), seed=3) == s
    assert len({ueadl.split_participants(ids, seed=k) for k in range(6)}) > 1
    assert ueadl.split_counts(11) == (8, 2, 1)
    assert ueadl.split_counts(3) == (1, 1, 1)
    assert ueadl.split_counts(20) == (14, 4, 2)
    with pytest.raises(DataError):
        ueadl.split_participants([])


def _real_root() -> Path | None:
    try:
        return ueadl.dataset_root()
    except DataError:
        return None


@pytest.mark.skipif(_real_root() is None, reason="UE-ADL dataset not available")
def test_real_dataset_lands_in_table3() -> None:
    root = _real_root()
    assert root is not None
    infos = ueadl.list_trials(root, participants=[1, 9], tasks=["F", "D"])
    assert len(infos) >= 20
    outside = np.concatenate([ueadl.load_trial(i.path).outside for i in infos])
    # Forward reach and drinking lie inside Table 3 almost everywhere (combing exceeds the elbow).
    assert outside.any(axis=1).mean() < 0.1
    fr = ueadl.load_trial(root / "ADL001" / "ADL001FR1angles.csv")
    # Forward reach: the elbow extends, the shoulder flexes.
    assert fr.q[-1, 3] < fr.q[0, 3] - math.radians(40)
    assert fr.q[-1, 1] > fr.q[0, 1] + math.radians(20)
    # The mirror claim: left and right trials of the same task agree (median within 12 deg).
    left = np.concatenate([ueadl.load_trial(i.path).q for i in infos if i.side == "L"])
    right = np.concatenate([ueadl.load_trial(i.path).q for i in infos if i.side == "R"])
    assert np.all(np.abs(np.median(left, 0) - np.median(right, 0)) < math.radians(12))
