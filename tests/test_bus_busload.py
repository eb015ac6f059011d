"""Bus load vs hand computation."""

import pytest

from vvdyno_rt.bus.busload import bus_load, bus_load_for_config, bus_load_from_dbc, frame_bits
from vvdyno_rt.bus.config import CanConfig


def test_frame_bits_hand_computed():
    # 8-byte base frame: SOF1+ID11+RTR1+IDE1+r0 1+DLC4 = 19, data 64, CRC15 -> 98 stuffable bits;
    # + CRC delim 1 + ACK 2 + EOF 7 + IFS 3 = 111; worst stuffing floor((98-1)/4) = 24 -> 135
    assert frame_bits(8) == (111, 135)
    assert frame_bits(0) == (47, 55)  # 34 stuffable -> floor(33/4) = 8
    assert frame_bits(4) == (79, 95)  # 66 stuffable -> floor(65/4) = 16
    # extended 29-bit: 54 + 8n + 13, stuff floor((54 + 8n - 1)/4)
    assert frame_bits(8, extended=True) == (131, 160)
    assert frame_bits(0, extended=True) == (67, 80)
    with pytest.raises(ValueError):
        frame_bits(9)


def test_our_catalogue_at_1_mbit():
    bl = bus_load_from_dbc(None, 1_000_000)
    by = {m.name: m for m in bl.messages}
    assert by["TorqueCell"].load_nominal == pytest.approx(111e3 / 1e6)
    assert by["TorqueCell"].load_worst == pytest.approx(135e3 / 1e6)
    assert by["DynoStatus"].load_worst == pytest.approx(13.5e3 / 1e6)
    assert by["ControlRequest"].cycle_time_ms is None and by["ControlRequest"].load_worst == 0.0
    # two 1 ms + two 10 ms frames
    assert bl.total_nominal == pytest.approx((2 * 1000 + 2 * 100) * 111 / 1e6)  # 24.42 %
    assert bl.total_worst == pytest.approx((2 * 1000 + 2 * 100) * 135 / 1e6)  # 29.7 %
    assert not bl.warning
    assert [m.frame_id for m in bl.messages] == sorted(m.frame_id for m in bl.messages)


def test_500_kbit_warns():
    bl = bus_load_from_dbc(None, 500_000)
    assert bl.total_worst == pytest.approx(0.594)
    assert bl.warning
    assert "WARNING" in bl.summary()
    # the two 1 ms frames alone: 44-54 % of 500 kbit/s (docs/can.md#catalogue)
    one_ms = [m for m in bl.messages if m.cycle_time_ms == 1]
    assert sum(m.load_nominal for m in one_ms) == pytest.approx(0.444)
    assert sum(m.load_worst for m in one_ms) == pytest.approx(0.54)


def test_overrides_and_config():
    bl = bus_load_from_dbc(None, 1_000_000, cycle_time_overrides_ms={"ControlRequest": 100})
    cr = [m for m in bl.messages if m.name == "ControlRequest"][0]
    assert cr.load_worst == pytest.approx(1350 / 1e6)
    cfg = bus_load_for_config(CanConfig(bitrate=250_000))
    assert cfg.bitrate == 250_000 and cfg.warning and cfg.total_worst == pytest.approx(4 * 0.297)
    assert set(cfg.as_dict()) >= {"bitrate", "messages", "total_nominal", "total_worst", "warning"}


def test_duplicates_counted_once():
    from vvdyno_rt.bus.catalogue import load_dbc

    msgs = load_dbc(None).messages
    assert bus_load(msgs + msgs, 1_000_000).total_worst == pytest.approx(0.297)
