"""Per-frame CPU cost of the CAN layer (prints JSON, microseconds per operation).

    python bench/bench_codec.py [--number N] [--repeat R]

Each figure is the best of R runs of N calls (the least disturbed run), in µs per call.
Compare figures within one run; absolute values depend on the machine.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import struct
import sys
import timeit
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402
import cantools  # noqa: E402
from cantools.autosar.end_to_end import check_profile2_crc, compute_profile2_crc  # noqa: E402

from vvdyno_rt.bus.codec import Codec  # noqa: E402
from vvdyno_rt.bus.tx import clamp as _clamp  # noqa: E402

from vvdyno_rt.bus.rx import RxState, drain


def _table_crc8_autosar():
    """Reference only (not used by the codec): table-driven CRC-8 AUTOSAR, to show what a
    hand-written CRC would save."""
    table = []
    for b in range(256):
        c = b
        for _ in range(8):
            c = ((c << 1) ^ 0x2F) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    table = bytes(table)

    def crc(payload, data_id):
        c = 0xFF
        for b in payload[1:]:
            c = table[c ^ b]
        c = table[c ^ data_id]
        return c ^ 0xFF

    return crc


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--number", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    N, R = a.number, a.repeat

    codec = Codec()
    tc = codec.messages["TorqueCell"]
    dc = codec.messages["DynoCommand"]
    tc_ids = tuple(range(0x10, 0x20))

    # 16 consecutive TorqueCell frames (counters 0..15): cycling through them is a valid stream
    tx = Codec()
    tc_frames = [tx.encode_torque_cell(100.0 + i, 250.0 - i) for i in range(16)]
    tc_data = [bytes(m.data) for m in tc_frames]
    data0 = tc_data[3]
    dc_values = {"DC_CRC": 0, "DC_Counter": 3, "DC_Enable": 1, "DC_U": 0.25}
    lim_u = codec._lim_u
    st = codec._tx_dc.stats

    S24 = struct.Struct("<i")
    SPEED_K = 0.01 * math.pi / 30.0
    TORQUE_K = 0.001
    DC_PACK = struct.Struct("<BBh4x")
    table_crc = _table_crc8_autosar()
    assert table_crc(data0, tc_ids[data0[1] & 15]) == data0[0] == compute_profile2_crc(data0, tc_ids[data0[1] & 15])

    def struct_unpack_scale(d=data0):
        speed = (S24.unpack_from(d, 1)[0] >> 8) * SPEED_K
        torque = (S24.unpack_from(d, 4)[0] >> 8) * TORQUE_K
        return speed, torque

    def struct_pack(u=0.25):
        return DC_PACK.pack(0, 3 | 16, round(u * 32767))

    class Cycle:
        def __init__(self, frames):
            self.frames, self.i = frames, 0

        def next(self):
            self.i = (self.i + 1) & 15
            return self.frames[self.i]

    cyc = Cycle(tc_frames)
    rx_codec = Codec()
    rx_check = rx_codec.check

    ch = "bench_codec_virtual"
    bus_a = can.Bus(interface="virtual", channel=ch)
    bus_b = can.Bus(interface="virtual", channel=ch)
    msg = tc_frames[0]
    state = RxState(Codec())

    cases = {
        "cantools_decode_simple_TorqueCell": lambda: tc.decode_simple(data0, False, True),
        "cantools_decode_TorqueCell_default": lambda: tc.decode(data0),
        "cantools_encode_strict_false_DynoCommand": lambda: dc.encode(dc_values, True, False, False),
        "cantools_encode_strict_true_DynoCommand": lambda: dc.encode(dc_values),
        "clamp_one_value": lambda: _clamp(0.25, lim_u, st),
        "e2e_compute_profile2_crc_cantools": lambda: compute_profile2_crc(data0, tc_ids[data0[1] & 15]),
        "e2e_check_profile2_crc_cantools": lambda: check_profile2_crc(data0, tc_ids[data0[1] & 15]),
        "e2e_table_crc8_reference_only": lambda: table_crc(data0, tc_ids[data0[1] & 15]),
        "struct_unpack_scale_TorqueCell": struct_unpack_scale,
        "struct_pack_DynoCommand": struct_pack,
        "can_Message_construction": lambda: can.Message(arbitration_id=0x11, is_extended_id=False, dlc=8,
                                                       data=bytearray(8), check=False),
        "codec_encode_dyno_command_full": lambda: codec.encode_dyno_command(0.25, True),
        "codec_encode_torque_cell_full": lambda: codec.encode_torque_cell(100.0, 250.0),
        "codec_encode_controller_status_full": lambda: codec.encode_controller_status(50.0, 120.0, 2, 0),
        "codec_check_TorqueCell_full": lambda: rx_check(cyc.next()),
        "codec_check_unknown_id": lambda: rx_check(can.Message(arbitration_id=0x7FF, check=False)),
        "virtual_send_recv_pair": lambda: (bus_a.send(msg), bus_b.recv(0)),
        "virtual_recv0_empty": lambda: bus_b.recv(0),
        "drain_empty_virtual": lambda: drain(bus_b, state, 64),
    }
    results = {}
    for name, fn in cases.items():
        t = timeit.Timer(fn)
        best = min(t.repeat(R, N)) / N * 1e6
        results[name] = round(best, 3)
    # one full receive+transmit tick: drain one TorqueCell + check + encode a command
    def tick():
        bus_a.send(cyc.next())
        drain(bus_b, state, 64)
        bus_b.send(codec.encode_dyno_command(0.1, True))
        bus_a.recv(0)

    results["tick_virtual_rx_check_encode_tx"] = round(min(timeit.Timer(tick).repeat(R, N // 4)) / (N // 4) * 1e6, 3)
    bus_a.shutdown()
    bus_b.shutdown()
    assert rx_codec.rx_stats().rejected == rx_codec.rx_stats().unknown_id, rx_codec.rx_stats()

    out = {
        "unit": "us_per_call",
        "python": platform.python_version(),
        "python_can": can.__version__,
        "cantools": cantools.__version__,
        "number": N,
        "repeat": R,
        "results": results,
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
