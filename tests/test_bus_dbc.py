"""The message catalogue dbc/vvdyno.dbc against docs/can.md#catalogue."""

import math

import pytest

from vvdyno_rt.bus import e2e
from vvdyno_rt.bus.catalogue import CONTROLLER_STATES, default_dbc_path, load_dbc


@pytest.fixture(scope="module")
def db():
    return load_dbc(None)


def sig(db, msg, name):
    return db.get_message_by_name(msg).get_signal_by_name(name)


def test_default_path_is_repo_dbc():
    p = default_dbc_path()
    assert p.name == "vvdyno.dbc" and p.is_file()


EXPECTED = {  # name: (id, cycle ms or None)
    "TorqueCell": (0x010, 1),
    "DynoCommand": (0x011, 1),
    "ControlRequest": (0x018, None),
    "DynoStatus": (0x020, 10),
    "ControllerStatus": (0x030, 10),
}


def test_messages_ids_cycles_classic(db):
    names = {m.name for m in db.messages}
    assert names == set(EXPECTED)
    for name, (fid, cyc) in EXPECTED.items():
        m = db.get_message_by_name(name)
        assert m.frame_id == fid
        assert m.length == 8 and not m.is_fd and not m.is_extended_frame
        assert (m.cycle_time or None) == cyc
        assert m.send_type == ("Event" if cyc is None else "Cyclic")
    # the 1 ms frames have the lowest IDs
    fast = [db.get_message_by_name(n).frame_id for n, (_, c) in EXPECTED.items() if c == 1]
    slow = [db.get_message_by_name(n).frame_id for n, (_, c) in EXPECTED.items() if c != 1]
    assert max(fast) < min(slow)


def _raw_range(s):
    if s.is_signed:
        return -(1 << (s.length - 1)), (1 << (s.length - 1)) - 1
    return 0, (1 << s.length) - 1


@pytest.mark.parametrize("msg,name,unit,lo,hi,max_res", [
    ("TorqueCell", "TC_Speed", "rpm", -10000, 10000, 0.1),
    ("TorqueCell", "TC_Torque", "N.m", -1500, 1500, 0.05),
    ("DynoStatus", "DS_DeltaP", "bar", -600, 600, 0.1),
    ("DynoStatus", "DS_Swash", "", -1, 1, 1e-4),
    ("DynoCommand", "DC_U", "", -1, 1, 1 / 32767 + 1e-12),
    ("ControllerStatus", "CS_WVirtual", "rpm", -10000, 10000, 0.1),
    ("ControllerStatus", "CS_TVehHat", "N.m", -1500, 1500, 0.05),
])
def test_units_ranges_resolution(db, msg, name, unit, lo, hi, max_res):
    s = sig(db, msg, name)
    assert s.unit in (unit, None) if unit == "" else s.unit == unit
    assert s.minimum == lo and s.maximum == hi
    assert s.scale <= max_res
    rlo, rhi = _raw_range(s)
    # the raw bits hold the whole range
    assert rlo * s.scale + s.offset <= lo + 1e-9 and rhi * s.scale + s.offset >= hi - 1e-9
    assert s.is_signed


def test_delta_p_covers_350_bar(db):
    s = sig(db, "DynoStatus", "DS_DeltaP")
    assert s.minimum <= 0 and s.maximum >= 350 and s.scale <= 0.1


def test_u_is_signed_16_bit_normalized(db):
    s = sig(db, "DynoCommand", "DC_U")
    assert s.length == 16 and s.is_signed
    assert math.isclose(s.scale * 32767, 1.0, rel_tol=1e-12)


def test_state_value_table(db):
    s = sig(db, "ControllerStatus", "CS_State")
    assert {str(v): k for k, v in s.choices.items()} == CONTROLLER_STATES
    assert s.minimum == 0 and s.maximum == 4


def test_e2e_layout_and_data_ids(db):
    all_ids = []
    for m in db.messages:
        crc = [s for s in m.signals if s.start == 0 and s.length == 8]
        ctr = [s for s in m.signals if s.start == 8 and s.length == 4]
        assert crc and ctr and crc[0].name.endswith("_CRC") and ctr[0].name.endswith("_Counter")
        assert crc[0].byte_order == ctr[0].byte_order == "little_endian"
        ids = e2e.data_ids_from_message(m)
        assert ids is not None and len(ids) == 16
        all_ids.extend(ids)
        assert "0x2F" in m.comment or "Profile 2" in m.comment
    assert len(set(all_ids)) == len(all_ids), "DataIDLists must be disjoint between messages"


def test_dbc_comment_documents_e2e():
    text = default_dbc_path().read_text()
    for needle in ("Profile 2", "0x2F", "DataIDList", "VVE2EDataIDList", "counter"):
        assert needle in text


def test_no_signal_overlap(db):
    for m in db.messages:
        bits = set()
        for s in m.signals:
            b = set(range(s.start, s.start + s.length))
            assert not bits & b, (m.name, s.name)
            bits |= b
        assert max(bits) < 64
