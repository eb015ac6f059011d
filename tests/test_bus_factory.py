"""Bus factory and the can: config section."""

import can
import pytest
from pydantic import ValidationError

from vvdyno_rt.bus.codec import Codec

from vvdyno_rt.bus.rx import RxState, drain
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.bus.factory import BusOpenError, can_filters_for, close_bus, open_bus


def test_config_defaults_and_forbid_extra():
    c = CanConfig()
    assert c.interface == "virtual" and c.bitrate == 1_000_000 and c.e2e and c.dbc is None
    assert c.signals.speed.message == "TorqueCell" and c.signals.speed.unit == "rpm"
    with pytest.raises(ValidationError, match="extra"):
        CanConfig.model_validate({"bitrate_kbps": 500})
    with pytest.raises(ValidationError, match="unknown python-can interface"):
        CanConfig(interface="vcan")
    with pytest.raises(ValidationError, match="signals.speed.unit"):
        CanConfig.model_validate({"signals": {"speed": {"unit": "deg_s"}}})
    with pytest.raises(ValidationError, match="loopback"):
        CanConfig(interface="remote", channel="ws://10.0.0.1:5000/")
    assert CanConfig(interface="remote", channel="ws://127.0.0.1:5000/").channel.endswith("5000/")
    with pytest.raises(ValidationError, match="one byte"):
        CanConfig(data_ids={"DynoCommand": tuple(range(250, 266))})


def test_open_virtual_pair():
    cfg = CanConfig(channel="test_factory_virtual")
    a, b = open_bus(cfg), open_bus(cfg)
    try:
        codec = Codec(cfg)
        a.send(codec.encode_dyno_command(0.5, True))
        st = RxState(Codec(cfg))
        assert drain(b, st) == 1 and st.dyno_command.u == pytest.approx(0.5, abs=1e-4)
        assert drain(a, st) == 0  # no echo of own frames
    finally:
        close_bus(a)
        close_bus(b)


def test_open_remote_failure_names_interface_and_channel():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    url = f"ws://127.0.0.1:{port}/"
    with pytest.raises(BusOpenError) as ei:
        open_bus(CanConfig(interface="remote", channel=url))
    assert "remote" in str(ei.value) and url in str(ei.value)


def test_socketcan_kwargs(monkeypatch):
    seen = {}

    def fake_bus(**kw):
        seen.update(kw)

        class B:
            socket = None

            def shutdown(self):
                pass

        return B()

    monkeypatch.setattr(can, "Bus", fake_bus)
    open_bus(CanConfig(interface="socketcan", channel="vcan0", error_frames=True))
    assert seen["interface"] == "socketcan" and seen["channel"] == "vcan0" and seen["ignore_config"]
    assert seen["ignore_rx_error_frames"] is False and seen["fd"] is False
    ids = {(f["can_id"], f["extended"]) for f in seen["can_filters"]}
    assert ids == {(0x010, False), (0x011, False), (0x018, False), (0x020, False), (0x030, False)}
    assert all(f["can_mask"] == 0x7FF for f in seen["can_filters"])
    seen.clear()
    open_bus(CanConfig(interface="socketcan", channel="can1", kernel_filters=False, error_frames=False))
    assert "can_filters" not in seen and seen["ignore_rx_error_frames"] is True
    seen.clear()
    open_bus(CanConfig(interface="pcan", channel="PCAN_USBBUS1", bitrate=500_000))
    assert seen["bitrate"] == 500_000 and seen["can_filters"]


def test_filters_for_extended():
    f = can_filters_for([(0x201, True), (0x10, False), (0x10, False)])
    assert f == [{"can_id": 0x10, "can_mask": 0x7FF, "extended": False},
                 {"can_id": 0x201, "can_mask": 0x1FFFFFFF, "extended": True}]


def test_socketcan_missing_interface_is_clear_error():
    with pytest.raises(BusOpenError, match=r"interface='socketcan' channel='vvdyno_nope0'"):
        open_bus(CanConfig(interface="socketcan", channel="vvdyno_nope0"))


@pytest.mark.vcan
def test_vcan_kernel_filters(vcan_channel):
    """Real SocketCAN (natively or in the QEMU guest of tests/harness): kernel filters drop
    foreign IDs, so the first None of recv(0) means empty; SO_RCVBUF is settable."""
    cfg = CanConfig(interface="socketcan", channel=vcan_channel, rx_buffer_bytes=1 << 20)
    a = open_bus(cfg)
    b = open_bus(cfg)
    try:
        codec = Codec(cfg)
        a.send(can.Message(arbitration_id=0x555, data=b"\1", is_extended_id=False))  # filtered in the kernel
        a.send(codec.encode_torque_cell(10.0, 20.0))
        st = RxState(Codec(cfg))
        import time

        time.sleep(0.01)
        assert drain(b, st) == 1
        assert st.take_cell() == pytest.approx((10.0, 20.0), abs=1e-3)
    finally:
        close_bus(a)
        close_bus(b)
