"""Config loading rejects unknown keys, wrong types and out-of-range values, naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from exoapp.config import AppConfig, load_config, to_dict
from exoapp.errors import ConfigError


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_defaults_are_the_papers() -> None:
    c = AppConfig().controller
    assert c.C_d == (10.0,) * 5 and c.K_d == (50.0,) * 5
    assert c.K_z == (1.5, 0.6, 0.7, 4.0, 1.8) and c.K_v == (1.1,) * 3
    assert (c.lambda1, c.chi1, c.chi2, c.lambda2) == (0.5, 0.04, 8.75, 1.5)
    assert AppConfig().loop.rate_hz == 1000.0


def test_file_overrides_and_round_trip(tmp_path: Path) -> None:
    p = _write(tmp_path, "[controller]\nK_d = [40, 40, 40, 40, 40]\n[loop]\nrate_hz = 500\n")
    cfg = load_config(p)
    assert cfg.controller.K_d == (40.0,) * 5 and cfg.loop.rate_hz == 500.0
    assert to_dict(cfg)["controller"]["K_d"] == [40.0] * 5


@pytest.mark.parametrize(
    ("text", "key", "what"),
    [
        ("[controller]\nK_q = 1\n", "controller.K_q", "unknown key"),
        ("[controlr]\n", "controlr", "unknown key"),
        ("[controller]\nk_g = 'big'\n", "controller.k_g", "expected a number"),
        ("[controller]\nK_d = [1, 2]\n", "controller.K_d", "expected 5 values"),
        ("[sea]\nstiffness_Nm_rad = [-300, 300, 150]\n", "sea.stiffness_Nm_rad", "out of range"),
        ("[loop]\nrate_hz = 1e9\n", "loop.rate_hz", "out of range"),
        ("[sim]\nsubsteps = 1.5\n", "sim.substeps", "expected an integer"),
        ("[sim]\ngui = 1\n", "sim.gui", "expected true/false"),
        (
            "[robot]\nq_min_deg = [0, -45, -30, -5, -30]\nq_max_deg = [-10, 115, 30, 120, 30]\n",
            "robot.q_min_deg",
            "inverted",
        ),
        ("[robot]\nq_max_deg = [30, 130, 30, 120, 30]\n", "robot.q_max_deg", "widens Table 3"),
        ("[robot]\ntau_max_Nm = [60, 49, 48, 48, 48]\n", "robot.tau_max_Nm", "exceeds Table 2"),
        ("[controller\n", "file", "invalid TOML"),
    ],
)
def test_bad_values_are_rejected_naming_the_key(tmp_path: Path, text: str, key: str, what: str) -> None:
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert e.value.key == key
    assert what in str(e.value)
    assert str(p) in str(e.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")


def test_reference_doc_is_current() -> None:
    from exoapp.config import reference_markdown

    doc = Path(__file__).resolve().parents[1] / "docs" / "config.md"
    assert doc.read_text() == reference_markdown(), "regenerate: exoapp config --reference > docs/config.md"
