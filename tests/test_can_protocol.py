"""CAN protocol and bus-load arithmetic: pack/unpack round trips at the range edges, load refusal."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exoapp.backends.can.layout import bus_loads
from exoapp.backends.can.load import check_load, frame_bits
from exoapp.backends.can.protocol import (
    MitRanges,
    Reply,
    pack_command,
    pack_reply,
    unpack_command,
    unpack_reply,
)
from exoapp.config import load_config
from exoapp.errors import ConfigError

AK = MitRanges()  # the manual's table
JM = MitRanges(4.0, 10.0, 60.0, 500.0, 5.0)


def _edge(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Values across the range, its edges, and beyond (which must clip)."""
    span = hi - lo
    return st.one_of(
        st.floats(lo, hi, allow_nan=False),
        st.sampled_from([lo, hi, lo + span * 1e-6, hi - span * 1e-6, 0.0 if lo < 0 < hi else lo]),
        st.floats(hi, hi + 10 * span, allow_nan=False),
        st.floats(lo - 10 * span, lo, allow_nan=False),
    )


def _clip(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


@settings(max_examples=300, deadline=None)
@given(
    r=st.sampled_from([AK, JM]),
    data=st.data(),
)
def test_command_round_trip_within_one_count(r: MitRanges, data: st.DataObject) -> None:
    p = data.draw(_edge(-r.p_max_rad, r.p_max_rad))
    v = data.draw(_edge(-r.v_max_rad_s, r.v_max_rad_s))
    kp = data.draw(_edge(0.0, r.kp_max))
    kd = data.draw(_edge(0.0, r.kd_max))
    t = data.draw(_edge(-r.t_max_Nm, r.t_max_Nm))
    frame = pack_command(r, p, v, kp, kd, t)
    assert len(frame) == 8
    res = r.resolution()
    got = unpack_command(r, frame)
    want = (
        _clip(p, -r.p_max_rad, r.p_max_rad),
        _clip(v, -r.v_max_rad_s, r.v_max_rad_s),
        _clip(kp, 0, r.kp_max),
        _clip(kd, 0, r.kd_max),
        _clip(t, -r.t_max_Nm, r.t_max_Nm),
    )
    for g, w, q in zip(
        got, want, (res["p_rad"], res["v_rad_s"], res["kp"], res["kd"], res["t_Nm"]), strict=True
    ):
        assert -q * (1 + 1e-9) <= g - w <= 1e-9, (g, w, q)  # truncation: never above, at most one count below


@settings(max_examples=300, deadline=None)
@given(
    r=st.sampled_from([AK, JM]),
    motor_id=st.integers(1, 127),
    temp=st.integers(0, 255),
    err=st.integers(0, 6),
    data=st.data(),
)
def test_reply_round_trip(r: MitRanges, motor_id: int, temp: int, err: int, data: st.DataObject) -> None:
    p = data.draw(_edge(-r.p_max_rad, r.p_max_rad))
    v = data.draw(_edge(-r.v_max_rad_s, r.v_max_rad_s))
    t = data.draw(_edge(-r.t_max_Nm, r.t_max_Nm))
    out = unpack_reply(r, pack_reply(r, motor_id, p, v, t, temp, err), Reply())
    res = r.resolution()
    assert out.motor_id == motor_id and out.temp_C == temp and out.error == err
    assert abs(out.p_rad - _clip(p, -r.p_max_rad, r.p_max_rad)) <= res["p_rad"] * 1.000001
    assert abs(out.v_rad_s - _clip(v, -r.v_max_rad_s, r.v_max_rad_s)) <= res["v_rad_s"] * 1.000001
    assert abs(out.t_Nm - _clip(t, -r.t_max_Nm, r.t_max_Nm)) <= res["t_Nm"] * 1.000001
    # A saturated position or velocity (at the range's edge or past it) is flagged: the truth may
    # lie beyond the range; and only a value within a step of an edge is.
    if abs(p) >= r.p_max_rad or abs(v) >= r.v_max_rad_s:
        assert out.at_edge
    if out.at_edge:
        step = 1.000001
        assert abs(p) >= r.p_max_rad - step * res["p_rad"] or abs(v) >= r.v_max_rad_s - step * res["v_rad_s"]


def test_manual_bytes() -> None:
    """Known frames: zero command is the mid-scale counts, and the extremes are all ones / zeros."""
    assert pack_command(AK, 12.5, 8.0, 500.0, 5.0, 144.0) == bytes([0xFF] * 8)
    assert pack_command(AK, -12.5, -8.0, 0.0, 0.0, -144.0) == bytes(8)
    # 0 maps to int(2^n-1)/2 truncated: 0x7FFF and 0x7FF, as the manual's C code does.
    assert pack_command(AK, 0.0, 0.0, 0.0, 0.0, 0.0) == bytes(
        [0x7F, 0xFF, 0x7F, 0xF0, 0x00, 0x00, 0x07, 0xFF]
    )
    with pytest.raises(ValueError):
        pack_command(AK, math.nan, 0, 0, 0, 0)


def test_frame_bits_match_the_standard() -> None:
    assert frame_bits(8) == (111, 135)
    assert frame_bits(0) == (47, 55)


def test_five_actuators_do_not_fit_one_bus_but_two_or_half_rate_do() -> None:
    """The issue's arithmetic, through the same code that refuses at startup."""
    one = {f"joint{i}": {"bus": 0} for i in range(1, 6)} | {"sensor_node": {"bus": 1}}
    cfg = load_config(None, {"can": one})
    loads = {b.bus.split(" ")[0]: b for b in bus_loads(cfg)}
    assert loads["bus0"].nominal == pytest.approx(10 * 111 / 1000)  # 111 %
    assert loads["bus0"].worst == pytest.approx(10 * 135 / 1000)  # 135 %
    with pytest.raises(ConfigError) as e:
        check_load(list(loads.values()), cfg.can.load_limit)
    msg = str(e.value)
    assert "bus0" in msg and "135 % worst-case" in msg and "limit 80 %" in msg and "rate_hz" in msg
    two = {f"joint{i}": {"bus": 0 if i <= 3 else 1} for i in range(1, 6)} | {"sensor_node": {"bus": 2}}
    loads2 = {b.bus.split(" ")[0]: b for b in bus_loads(load_config(None, {"can": two}))}
    assert loads2["bus0"].worst == pytest.approx(6 * 135 / 1000)  # 3 actuators: 81 %, refused
    split = {
        "joint1": {"bus": 0},
        "joint2": {"bus": 0},
        "joint3": {"bus": 0},
        "joint4": {"bus": 1},
        "joint5": {"bus": 1},
        "sensor_node": {"bus": 2},
    }
    half = {f"joint{i}": {"bus": 0, "rate_hz": 500.0} for i in range(1, 6)} | {"sensor_node": {"bus": 1}}
    lh = {b.bus.split(" ")[0]: b for b in bus_loads(load_config(None, {"can": half}))}
    assert lh["bus0"].worst == pytest.approx(5 * 135 / 1000)  # 67.5 %: fits
    check_load([lh["bus0"]], 0.8)
    # Two buses for the five actuators (2 + 3 per bus would be 54 % and 81 %; 2 + 2 + node bus fit).
    ls = {b.bus.split(" ")[0]: b for b in bus_loads(load_config(None, {"can": split}))}
    assert ls["bus1"].worst == pytest.approx(4 * 135 / 1000)


def test_default_layout_fits_and_bad_rate_is_refused() -> None:
    cfg = load_config(None)
    check_load(bus_loads(cfg), cfg.can.load_limit)  # the shipped layout starts
    with pytest.raises(ConfigError, match="does not divide"):
        bus_loads(load_config(None, {"can": {"joint1": {"rate_hz": 300.0}}}))
    with pytest.raises(ConfigError, match="already"):
        bus_loads(load_config(None, {"can": {"joint1": {"bus": 1, "can_id": 3}}}))
