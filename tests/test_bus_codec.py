"""Codec: round trips, resolution, clamping, non-finite values, E2E checks, signal mapping,
RxState and drain."""

import math
import textwrap

import can
import pytest

from vvdyno_rt.bus import e2e


def e2e_ok(payload, data_ids) -> bool:
    """Byte 0 is the Profile 2 CRC of the payload (the test's own check, independent of the codec's checker)."""
    return len(payload) >= 2 and e2e.compute_crc(payload, data_ids) == payload[0]
from vvdyno_rt.bus.catalogue import BAR_TO_PA, KIND_CELL, KIND_CONTROL_REQUEST, KIND_CONTROLLER_STATUS, KIND_DYNO_COMMAND, KIND_DYNO_STATUS, RPM_TO_RAD_S
from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.bus.auth import ControlClient
from vvdyno_rt.bus.rx import DrainStats, RxState, drain
from vvdyno_rt.bus.config import CanConfig

RPM = RPM_TO_RAD_S


@pytest.fixture
def codec():
    return Codec()


def fresh():
    return Codec()


# ----------------------------------------------------------------------------- round trips


def test_round_trip_torque_cell(codec):
    rx = fresh()
    for w, t in [(0.0, 0.0), (104.72, 250.0), (-523.6, -1499.0), (1000.0, 1499.999)]:
        f = rx.check(codec.encode_torque_cell(w, t, status=0))
        assert f.kind == KIND_CELL
        assert f.values.speed_rad_s == pytest.approx(w, abs=0.005 * RPM + 1e-12)
        assert f.values.torque_nm == pytest.approx(t, abs=0.0005 + 1e-12)
        assert f.values.status == 0
    f = rx.check(codec.encode_torque_cell(1.0, 1.0, status=5))
    assert f.values.status == 5


def test_round_trip_dyno_command(codec):
    rx = fresh()
    for u, en in [(0.0, False), (0.5, True), (-1.0, True), (1.0, True), (-0.123456, False)]:
        f = rx.check(codec.encode_dyno_command(u, en))
        assert f.kind == KIND_DYNO_COMMAND
        assert f.values.u == pytest.approx(u, abs=0.5 / 32767 + 1e-12)
        assert f.values.enable is en


def test_round_trip_dyno_status(codec):
    rx = fresh()
    for dp, sw, fb in [(0.0, 0.0, 0), (2100 * 6894.757, 0.42, 0x11), (-50e5, -1.0, 255), (600e5, 1.0, 1)]:
        f = rx.check(codec.encode_dyno_status(dp, sw, fb))
        assert f.kind == KIND_DYNO_STATUS
        assert f.values.dp_pa == pytest.approx(dp, abs=0.01 * BAR_TO_PA + 1e-6)
        assert f.values.swash == pytest.approx(sw, abs=0.5 / 32767 + 1e-12)
        assert f.values.fault_bits == fb


def test_round_trip_controller_status(codec):
    rx = fresh()
    for w, t, s, fc in [(0.0, 0.0, 0, 0), (300.0, -120.0, 2, 0), (-50.0, 1500.0, 3, 17), (1.0, 1.0, "STOPPING", 255)]:
        f = rx.check(codec.encode_controller_status(w, t, s, fc))
        assert f.kind == KIND_CONTROLLER_STATUS
        assert f.values.w_v_rad_s == pytest.approx(w, abs=0.005 * RPM + 1e-12)
        assert f.values.t_veh_hat_nm == pytest.approx(t, abs=0.025 + 1e-12)
        assert f.values.state == (4 if s == "STOPPING" else s)
        assert f.values.fault_code == fc


def keyed(key_file) -> Codec:
    """A receiver with ControlRequest authentication (the daemon's side)."""
    return Codec(CanConfig(control_key_file=key_file))


def test_round_trip_control_request(codec, control_key):
    key_file, key = control_key
    rx, cl = keyed(key_file), ControlClient(codec, key)
    for en, rs in [(False, False), (True, False), (False, True), (True, True)]:
        f = rx.check(cl.request(en, rs))
        assert f.kind == KIND_CONTROL_REQUEST
        assert f.values == (en, rs)
    assert rx.checkers["ControlRequest"].stats.accepted == 4


# ----------------------------------------------------------------------------- ControlRequest authentication
# review item 3: "one ControlRequest from a fresh client takes the daemon READY -> RUNNING"; CRC data IDs are
# public, so E2E alone authenticates nothing. Each case: the reproduction is refused and counted, never accepted.


def _refusals(rx: Codec) -> dict:
    s = rx.checkers["ControlRequest"].stats
    return {"auth_failed": s.auth_failed, "freshness_failed": s.freshness_failed, "accepted": s.accepted}


def test_unauthenticated_request_with_a_valid_crc_is_refused_and_counted(control_key):
    key_file, key = control_key
    rx = keyed(key_file)
    tx = fresh()  # one sender: its E2E counter runs on, so every frame below reaches the authentication
    m = tx.encode_control_request(True, False)  # what anyone on the bus can send: valid E2E, no MAC
    assert e2e_ok(m.data, e2e.data_ids_from_message(rx.messages["ControlRequest"]))
    assert rx.check(m) is None
    assert _refusals(rx) == {"auth_failed": 1, "freshness_failed": 0, "accepted": 0}
    # a wrong key, and a genuine frame with its enable bit flipped (CRC fixed up): refused as well
    assert rx.check(ControlClient(tx, bytes(16)).request(True)) is None
    good = ControlClient(tx, key).request(False)
    data = bytearray(good.data)
    data[1] |= 0x10  # CR_Enable
    data[0] = e2e.compute_crc(data, e2e.data_ids_from_message(rx.messages["ControlRequest"]))
    assert rx.check(can.Message(arbitration_id=good.arbitration_id, data=data, is_extended_id=False)) is None
    assert _refusals(rx)["auth_failed"] == 3 and rx.rx_stats().rejected == 3 and rx.rx_stats().accepted == 0
    assert rx.checkers["ControlRequest"].refused == 3


def test_replayed_and_stale_requests_are_refused_as_freshness(control_key):
    key_file, key = control_key
    rx = keyed(key_file)
    auth = rx.checkers["ControlRequest"].auth
    now = [1_700_000_000_000]
    auth.clock_ms = lambda: now[0]
    tx = fresh()
    cl = ControlClient(tx, key, clock_ms=lambda: now[0])
    enable = cl.request(True)
    assert rx.check(enable) is not None
    for _ in range(3):  # newer requests (stop), then the recorded enable replayed
        now[0] += 10
        assert rx.check(cl.request(False)) is not None
    replay = can.Message(arbitration_id=enable.arbitration_id, data=bytes(enable.data), is_extended_id=False)
    rx.reset_rx()  # even past the E2E counter check (which would call a plain repeat a repeated counter)
    assert rx.check(replay) is None
    assert _refusals(rx) == {"auth_failed": 0, "freshness_failed": 1, "accepted": 4}
    # a genuine request from a clock 5 s behind (outside can.control_freshness_window_ms): refused
    late = ControlClient(tx, key, clock_ms=lambda: now[0] - 5000)
    assert rx.check(late.request(True)) is None
    assert _refusals(rx)["freshness_failed"] == 2
    # the same replay much later (a daemon restart: last accepted is 0 again): refused, outside the window
    rx2 = keyed(key_file)
    rx2.checkers["ControlRequest"].auth.clock_ms = lambda: now[0] + 60_000
    assert rx2.check(replay) is None and _refusals(rx2)["freshness_failed"] + _refusals(rx2)["auth_failed"] == 1
    # the truncated freshness wraps every 2^24 ms (4.7 h): the full value is rebuilt around our clock
    now[0] = (now[0] | 0xFFFFFF) - 2  # 3 ms before a wrap of the low 24 bits
    cl2 = ControlClient(tx, key, clock_ms=lambda: now[0] + 5)  # the sender's clock already past the wrap
    rx3 = keyed(key_file)
    rx3.checkers["ControlRequest"].auth.clock_ms = lambda: now[0]
    assert rx3.check(cl2.request(True)) is not None


def test_without_a_key_every_request_is_refused_unless_auth_is_off(control_key):
    _, key = control_key
    rx = Codec()  # can.control_key_file unset
    assert rx.check(ControlClient(fresh(), key).request(True)) is None
    assert _refusals(rx)["auth_failed"] == 1
    assert "no control key" in rx.checkers["ControlRequest"].refused_reason
    legacy = Codec(CanConfig(control_auth=False))  # needs supervisor.unsafe_acknowledge: [control_auth]
    assert legacy.check(fresh().encode_control_request(True, False)) is not None


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604])
def test_key_file_readable_by_others_is_refused(tmp_path, mode):
    from vvdyno_rt.config import ConfigError, load_config

    f = tmp_path / "k"
    f.write_text("00" * 16)
    f.chmod(mode)
    with pytest.raises(ConfigError, match=r"can\.control_key_file.*(group/others|chmod 600)"):
        load_config([], [f"can.control_key_file={f}"])
    with pytest.raises(ConfigError, match=r"can\.control_key_file"):
        load_config([], [f"can.control_key_file={tmp_path / 'missing'}"])
    f.chmod(0o600)
    f.write_text("zz")
    with pytest.raises(ConfigError, match=r"can\.control_key_file.*128-bit"):
        load_config([], [f"can.control_key_file={f}"])


def test_control_auth_off_needs_an_acknowledgement():
    from vvdyno_rt.config import ConfigError, load_config, unsafe_settings

    with pytest.raises(ConfigError, match="control_auth"):
        load_config([], ["can.control_auth=false"])
    cfg = load_config([], ["can.control_auth=false", "supervisor.unsafe_acknowledge=[control_auth]"])
    assert any("authentication is off" in w for w in unsafe_settings(cfg))


def test_frames_are_classic_8_byte_standard(codec):
    for m in (codec.encode_torque_cell(1, 2), codec.encode_dyno_command(0.1, True), codec.encode_control_request(1, 0),
              codec.encode_dyno_status(1e7, 0.2, 0), codec.encode_controller_status(1, 2, 1, 0)):
        assert m.dlc == 8 and len(m.data) == 8 and not m.is_extended_id and not m.is_fd
        assert e2e_ok(m.data, e2e.data_ids_from_message(codec.db.get_message_by_frame_id(m.arbitration_id)))


# ----------------------------------------------------------------------------- resolution, clamping, NaN


def test_resolution():
    tx, rx = fresh(), fresh()
    # one LSB of speed is 0.01 rpm, of torque 0.001 N.m, of U 1/32767
    a = rx.check(tx.encode_torque_cell(0.01 * RPM, 0.001)).values
    assert a.speed_rad_s == pytest.approx(0.01 * RPM) and a.torque_nm == pytest.approx(0.001)
    b = rx.check(tx.encode_dyno_command(1 / 32767, True)).values
    assert b.u == pytest.approx(1 / 32767)
    c = rx.check(tx.encode_dyno_status(0.02e5, 0, 0)).values
    assert c.dp_pa == pytest.approx(0.02e5)


def test_clamping_at_range_limits():
    tx, rx = fresh(), fresh()
    v = rx.check(tx.encode_torque_cell(1e9, -1e9)).values
    assert v.speed_rad_s == pytest.approx(10000 * RPM) and v.torque_nm == pytest.approx(-1500)
    v = rx.check(tx.encode_torque_cell(-20000 * RPM, 1500.0001)).values
    assert v.speed_rad_s == pytest.approx(-10000 * RPM) and v.torque_nm == pytest.approx(1500)
    assert rx.check(tx.encode_dyno_command(1.7, True)).values.u == 1.0
    assert rx.check(tx.encode_dyno_command(-3, True)).values.u == -1.0
    v = rx.check(tx.encode_dyno_status(1e9, 2.0, 999)).values
    assert v.dp_pa == pytest.approx(600e5) and v.swash == 1.0 and v.fault_bits == 255
    v = rx.check(tx.encode_controller_status(1e6, -1e6, 9, -4)).values
    assert v.w_v_rad_s == pytest.approx(10000 * RPM) and v.t_veh_hat_nm == -1500 and v.state == 4 and v.fault_code == 0
    st = tx.tx_stats()
    assert st["TorqueCell"]["clamped"] == 4 and st["DynoCommand"]["clamped"] == 2
    assert st["DynoStatus"]["clamped"] == 3 and st["ControllerStatus"]["clamped"] == 4
    assert tx.tx_nonfinite() == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, None, "x", 10 ** 400])
def test_nonfinite_never_reaches_bus(bad):
    tx, rx = fresh(), fresh()
    assert rx.check(tx.encode_dyno_command(bad, True)).values.u == 0.0
    v = rx.check(tx.encode_torque_cell(bad, bad)).values
    assert v.speed_rad_s == 0.0 and v.torque_nm == 0.0
    v = rx.check(tx.encode_dyno_status(bad, bad, bad)).values
    assert v == (0.0, 0.0, 0)
    v = rx.check(tx.encode_controller_status(bad, bad, bad, bad)).values
    assert v.w_v_rad_s == 0.0 and v.t_veh_hat_nm == 0.0
    assert tx.tx_nonfinite() == 1 + 2 + 3 + 4
    assert rx.rx_stats().rejected == 0


def test_each_encoder_has_its_own_counter(codec):
    ctr = lambda m: m.data[1] & 0x0F  # noqa: E731
    a = [ctr(codec.encode_dyno_command(0, False)) for _ in range(20)]
    b = [ctr(codec.encode_torque_cell(0, 0)) for _ in range(3)]
    assert a == [i & 15 for i in range(20)]
    assert b == [0, 1, 2]


def test_numpy_floats_accepted():
    np = pytest.importorskip("numpy")
    tx, rx = fresh(), fresh()
    assert rx.check(tx.encode_dyno_command(np.float64(0.25), np.bool_(True))).values.u == pytest.approx(0.25, abs=1e-4)
    assert rx.check(tx.encode_dyno_command(np.float32("nan"), True)).values.u == 0.0


# ----------------------------------------------------------------------------- E2E on receive


def _tc_frames(n, tx=None):
    tx = tx or fresh()
    return [tx.encode_torque_cell(i * 0.1, i * 0.5) for i in range(n)]


def test_flipped_bit_is_bad_crc():
    rx = fresh()
    frames = _tc_frames(8 * 8)
    for k, m in enumerate(frames):
        bit = k % 64
        m.data[bit // 8] ^= 1 << (bit % 8)
        assert rx.check(m) is None
    st = rx.checkers["TorqueCell"].stats
    assert st.bad_crc == 64 and st.rejected == 64 and st.accepted == 0


def test_wrong_data_id_list_is_bad_crc():
    """A TorqueCell payload placed on the DynoCommand ID fails (disjoint data IDs)."""
    rx = fresh()
    m = fresh().encode_torque_cell(1, 1)
    m.arbitration_id = 0x011
    assert rx.check(m) is None
    assert rx.checkers["DynoCommand"].stats.bad_crc == 1


def test_repeated_counter():
    rx = fresh()
    f = _tc_frames(3)
    assert rx.check(f[0]) and rx.check(f[1])
    assert rx.check(f[1]) is None
    assert rx.check(f[2]) is not None
    assert rx.checkers["TorqueCell"].stats.repeated_counter == 1


def test_lost_frames_counted_and_accepted():
    rx = fresh()
    f = _tc_frames(10)
    for i in (0, 1, 3, 6, 7):  # lose 2, then 4 and 5
        assert rx.check(f[i]) is not None
    st = rx.checkers["TorqueCell"].stats
    assert st.lost_frames == 3 and st.counter_gaps == 2 and st.rejected == 0


def test_counter_jump_rejected_then_resync():
    rx = fresh()
    f = _tc_frames(12)
    assert rx.check(f[0]) and rx.check(f[1])
    assert rx.check(f[7]) is None  # 5 lost > max_lost_frames=3
    assert rx.check(f[8]) is not None  # resynchronised
    st = rx.checkers["TorqueCell"].stats
    assert st.counter_jump == 1 and st.accepted == 3


def test_max_lost_frames_config():
    rx = Codec(CanConfig(max_lost_frames=0))
    f = _tc_frames(4)
    assert rx.check(f[0]) and rx.check(f[2]) is None
    assert rx.checkers["TorqueCell"].stats.counter_jump == 1


def test_second_sender_interleaving_detected():
    rx = fresh()
    a_tx, b_tx = fresh(), fresh()
    for _ in range(6):
        b_tx.encode_torque_cell(0, 0)  # B's counter runs 6 ahead
    a = [a_tx.encode_torque_cell(1.0, 1.0) for _ in range(20)]
    b = [b_tx.encode_torque_cell(2.0, 2.0) for _ in range(20)]
    for m in a[:4]:
        assert rx.check(m) is not None
    results = []
    for i in range(4, 20):
        results.append(rx.check(b[i - 4]))
        results.append(rx.check(a[i]))
    st = rx.checkers["TorqueCell"].stats
    assert st.second_sender >= 25
    assert sum(r is not None for r in results) <= 2


def test_second_sender_a_a_b_pattern():
    rx = fresh()
    a_tx, b_tx = fresh(), fresh()
    for _ in range(9):
        b_tx.encode_dyno_command(0, False)
    a = [a_tx.encode_dyno_command(0.1, True) for _ in range(40)]
    b = [b_tx.encode_dyno_command(0.9, True) for _ in range(20)]
    seq = []
    ai = bi = 0
    for k in range(60):
        if k % 3 == 2:
            seq.append(b[bi]); bi += 1
        else:
            seq.append(a[ai]); ai += 1
    for m in seq:
        rx.check(m)
    st = rx.checkers["DynoCommand"].stats
    assert st.second_sender >= 20, st


def test_second_sender_by_rate():
    """Two senders whose counters happen to agree: repeated counters, and above the
    nominal rate the window limit triggers."""
    rx = fresh()
    tx = fresh()
    t0 = 1000.0
    accepted = 0
    for i in range(400):  # 400 frames in 100 ms for a 1 ms message (4x nominal)
        m = tx.encode_torque_cell(0, 0)
        m.timestamp = t0 + i * 0.00025
        accepted += rx.check(m) is not None
    st = rx.checkers["TorqueCell"].stats
    # window 50 ms, limit ceil(3 * 51) = 153 frames; 4x nominal gives ~200 per window
    assert st.second_sender >= 80 and accepted <= 320
    # nominal rate with jitter is fine
    rx2, tx2 = fresh(), fresh()
    for i in range(400):
        m = tx2.encode_torque_cell(0, 0)
        m.timestamp = t0 + i * 0.001 + (0.0004 if i % 2 else 0.0)
        assert rx2.check(m) is not None
    rx3 = Codec(CanConfig(rate_check_factor=None))
    tx3 = fresh()
    for i in range(400):
        m = tx3.encode_torque_cell(0, 0)
        m.timestamp = t0 + i * 0.00001
        assert rx3.check(m) is not None


def test_event_message_has_no_rate_check(control_key):
    key_file, key = control_key
    rx, cl = keyed(key_file), ControlClient(fresh(), key)
    for i in range(100):
        m = cl.request(True, False)
        m.timestamp = 5.0 + i * 1e-6
        assert rx.check(m) is not None


def test_e2e_off():
    rx = Codec(CanConfig(e2e=False))
    m = fresh().encode_dyno_command(0.5, True)
    m.data[0] ^= 0xFF
    assert rx.check(m) is not None
    assert rx.check(m) is not None  # no counter check either
    tx = Codec(CanConfig(e2e=False))
    frames = [tx.encode_dyno_command(0.0, False) for _ in range(3)]
    assert [f.data[1] & 15 for f in frames] == [0, 1, 2] and all(f.data[0] == 0 for f in frames)


def test_dlc_error_remote_unknown_extended():
    rx = fresh()
    good = fresh().encode_dyno_command(0.2, True)
    short = can.Message(arbitration_id=0x011, is_extended_id=False, data=good.data[:7], dlc=7, check=False)
    mismatch = can.Message(arbitration_id=0x011, is_extended_id=False, data=good.data, dlc=6, check=False)
    fd = can.Message(arbitration_id=0x011, is_extended_id=False, is_fd=True, data=bytes(64), dlc=64, check=False)
    err = can.Message(is_error_frame=True, arbitration_id=0x20000004, data=bytes(8), check=False)
    rtr = can.Message(arbitration_id=0x011, is_extended_id=False, is_remote_frame=True, dlc=8, check=False)
    unk = can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8), check=False)
    ext = can.Message(arbitration_id=0x011, is_extended_id=True, data=good.data, check=False)
    for m in (short, mismatch, fd, err, rtr, unk, ext):
        assert rx.check(m) is None
    st = rx.rx_stats()
    assert st.bad_dlc == 3 and st.error_frame == 1 and st.remote_frame == 1 and st.unknown_id == 2
    assert st.rejected == 7
    assert rx.last_error_frame is err
    assert rx.check(good) is not None


def test_garbage_objects_do_not_raise():
    rx = fresh()
    for junk in (None, object(), 42, "frame"):
        assert rx.check(junk) is None
    assert rx.rx_stats().decode_error == 4


def test_config_data_ids_override():
    ids = tuple(range(0xA0, 0xB0))
    cfg = CanConfig(data_ids={"DynoCommand": ids})
    tx, rx_default = Codec(cfg), fresh()
    m = tx.encode_dyno_command(0.3, True)
    assert e2e_ok(m.data, ids)
    assert rx_default.check(m) is None and rx_default.rx_stats().bad_crc == 1
    assert Codec(cfg).check(m) is not None


def test_config_errors():
    with pytest.raises(ValueError, match="unknown messages"):
        Codec(CanConfig(e2e_exempt=("Nope",)))
    with pytest.raises(Exception, match="16 data IDs"):
        CanConfig(data_ids={"DynoCommand": (1, 2, 3)})
    with pytest.raises(ValueError, match="not in message"):
        Codec(CanConfig.model_validate({"signals": {"speed": {"signal": "TC_Nope"}}}))


# ----------------------------------------------------------------------------- foreign torque cell

CELL_DBC = textwrap.dedent('''\
    VERSION ""
    NS_ :
    BS_:
    BU_: T40
    BO_ 2147484161 T40_Speed: 8 T40
     SG_ SpeedRadS : 0|32@1- (0.0001,0) [-2000|2000] "rad/s" Vector__XXX
     SG_ Spare : 32|8@1+ (1,0) [0|255] "" Vector__XXX
    BO_ 514 T40_Torque: 4 T40
     SG_ TorqueKNm : 0|32@1- (1e-06,0) [-5|5] "kN.m" Vector__XXX
    BA_DEF_ BO_  "GenMsgCycleTime" INT 0 65535;
    BA_DEF_DEF_  "GenMsgCycleTime" 0;
    BA_ "GenMsgCycleTime" BO_ 2147484161 1;
    BA_ "GenMsgCycleTime" BO_ 514 1;
    ''')


@pytest.fixture
def cell_cfg(tmp_path):
    p = tmp_path / "t40.dbc"
    p.write_text(CELL_DBC)
    return CanConfig.model_validate({
        "e2e_exempt": ["T40_Speed", "T40_Torque"],
        "signals": {
            "speed": {"dbc": str(p), "message": "T40_Speed", "signal": "SpeedRadS", "unit": "rad_s", "sign": -1,
                      "offset_rad_s": 0.5},
            "torque": {"dbc": str(p), "message": "T40_Torque", "signal": "TorqueKNm", "unit": "kN_m",
                       "offset_nm": -2.0},
        },
    })


def test_foreign_cell_two_frames(cell_cfg):
    tx, rx = Codec(cell_cfg), Codec(cell_cfg)
    frames = tx.encode_cell(100.0, 300.0)
    assert [m.arbitration_id for m in frames] == [0x201, 0x202]
    assert frames[0].is_extended_id and not frames[1].is_extended_id and frames[1].dlc == 4
    sp = rx.check(frames[0]).values
    tq = rx.check(frames[1]).values
    assert sp.speed_rad_s == pytest.approx(100.0, abs=1e-3) and sp.torque_nm is None
    assert tq.torque_nm == pytest.approx(300.0, abs=1e-2) and tq.speed_rad_s is None
    # the raw DBC values carry the sign, unit and offset of the cell
    raw = rx.checkers["T40_Speed"].message.decode(frames[0].data)["SpeedRadS"]
    assert raw == pytest.approx(-(100.0 - 0.5), abs=1e-3)
    raw = rx.checkers["T40_Torque"].message.decode(frames[1].data)["TorqueKNm"]
    assert raw == pytest.approx((300.0 + 2.0) / 1000, abs=1e-5)
    # our TorqueCell is not a cell message any more
    assert "TorqueCell" not in rx.checkers
    assert rx.check(fresh().encode_torque_cell(1, 1)) is None and rx.stats.unknown_id == 1


def test_foreign_cell_needs_e2e_decision(cell_cfg):
    cfg = cell_cfg.model_copy(update={"e2e_exempt": ()})
    with pytest.raises(ValueError, match="no Profile 2 data IDs"):
        Codec(cfg)


def test_rxstate_newest_complete_pair(cell_cfg):
    tx, rx = Codec(cell_cfg), Codec(cell_cfg)
    st = RxState(rx)
    s1, t1 = tx.encode_cell(10.0, 100.0)
    s2, t2 = tx.encode_cell(20.0, 200.0)
    s3, _ = tx.encode_cell(30.0, 300.0)
    st(s1)
    assert st.take_cell() is None
    st(t1)
    assert st.take_cell() == pytest.approx((10.0, 100.0), abs=1e-2)
    assert st.take_cell() is None
    st(s2)
    st(s3)  # newer speed replaces the pending one
    st(t2)
    assert st.take_cell() == pytest.approx((30.0, 200.0), abs=1e-2)
    assert st.cell_seq == 2


def test_rxstate_own_messages(control_key):
    key_file, key = control_key
    tx, rx = fresh(), keyed(key_file)
    st = RxState(rx)
    cl = ControlClient(tx, key)
    st(tx.encode_torque_cell(5.0, 6.0))
    st(tx.encode_dyno_status(200e5, 0.3, 0))
    st(cl.request(True, True))
    st(cl.request(True, False))
    st(tx.encode_control_request(True, True))  # unauthenticated: refused, no reset latched by it
    st(tx.encode_dyno_command(0.4, True))
    st(tx.encode_controller_status(1.0, 2.0, 2, 0))
    assert st.take_cell() == pytest.approx((5.0, 6.0), abs=1e-3)
    assert st.dyno_status.dp_pa == pytest.approx(200e5) and st.dyno_status_seq == 1
    assert st.control_request == (True, False) and st.control_request_seq == 2
    assert st.take_reset() is True and st.take_reset() is False  # latched reset pulse
    assert st.control_refused == (1, "MAC wrong (forged or wrong key)")
    assert st.dyno_command.enable and st.controller_status.state == 2


# ----------------------------------------------------------------------------- drain


def test_drain_virtual_superseded_and_bounded():
    ch = "test_drain_virtual"
    a = can.Bus(interface="virtual", channel=ch)
    b = can.Bus(interface="virtual", channel=ch)
    try:
        tx, rx = fresh(), fresh()
        st = RxState(rx)
        for i in range(5):
            a.send(tx.encode_torque_cell(float(i), 1.0))
        a.send(tx.encode_dyno_status(1e7, 0, 0))
        ds = DrainStats()
        assert drain(b, st, 64, stats=ds) == 6
        assert ds.superseded == 4 and st.cell_seq == 5
        assert st.take_cell()[0] == pytest.approx(4.0, abs=1e-3)
        assert rx.rx_stats().rejected == 0
        for i in range(10):
            a.send(tx.encode_dyno_command(0, True))
        assert drain(b, st, 4, stats=ds) == 4 and ds.truncated == 1
        assert drain(b, st, 64, stats=ds) == 6
        assert drain(b, st, 64, stats=ds) == 0
    finally:
        a.shutdown()
        b.shutdown()


def test_drain_keeps_going_past_software_filter_none():
    ch = "test_drain_swfilter"
    a = can.Bus(interface="virtual", channel=ch)
    b = can.Bus(interface="virtual", channel=ch, can_filters=[{"can_id": 0x010, "can_mask": 0x7FF}])
    try:
        tx = fresh()
        for i in range(3):
            a.send(can.Message(arbitration_id=0x555, data=b"\0", is_extended_id=False))
            a.send(tx.encode_torque_cell(float(i), 0.0))
        got = []
        n = drain(b, got.append, 64)
        assert n == 3 and all(m.arbitration_id == 0x010 for m in got)
        # without extra polls the first filtered frame stops the drain
        for i in range(2):
            a.send(can.Message(arbitration_id=0x555, data=b"\0", is_extended_id=False))
            a.send(tx.encode_torque_cell(float(i), 0.0))
        assert drain(b, got.append, 64, extra_polls=0) == 0
    finally:
        a.shutdown()
        b.shutdown()
