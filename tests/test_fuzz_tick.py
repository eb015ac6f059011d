"""Fuzz the daemon's receive -> decode -> supervise -> command path with >= 10^5 generated frames (any ID,
DLC, payload, timing, error and remote frames, mixed with valid traffic): no exception escapes, every frame
is accounted for (accepted or counted as rejected), the command stays finite and within limits, and it is the
safe value whenever the supervisor is not RUNNING."""

import math
import random

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.config import Config
from vvdyno_rt.daemon import Daemon
from vvdyno_rt.supervisor import State

OUR_IDS = [0x010, 0x011, 0x018, 0x020, 0x030]
FRAMES_PER_EXAMPLE = 500
EXAMPLES = 220  # 220 x 500 = 110 000 frames
TOTAL = {"frames": 0}

KINDS = ["raw", "raw", "raw", "error", "remote", "cell", "cell", "cell", "status", "request"]


def draw_spec(r):
    """One frame spec from a seeded Random (hypothesis draws the seed and the timing: failures shrink to them)."""
    kind = r.choice(KINDS)
    if kind == "raw":
        aid = r.choice([r.choice(OUR_IDS), r.randrange(0x800), r.randrange(0x800, 0x20000000)])
        return (kind, aid, r.randbytes(r.randrange(9)), False)
    if kind == "error":
        return (kind, r.randrange(0x800), r.randbytes(r.randrange(9)), False)
    if kind == "remote":
        return (kind, r.choice(OUR_IDS), b"", r.random() < 0.5)
    corrupt = r.random() < 0.2
    if kind == "cell":
        return (kind, r.uniform(-2000, 2000), r.uniform(-2000, 2000), corrupt)
    if kind == "status":
        return (kind, r.uniform(-1e8, 1e8), r.uniform(-2, 2), corrupt)
    return (kind, r.random() < 0.8, r.random() < 0.1, corrupt)


def build(spec, enc: Codec) -> can.Message:
    kind = spec[0]
    if kind == "raw":
        _, aid, data, _ = spec
        return can.Message(arbitration_id=aid, data=data, is_extended_id=aid > 0x7FF, check=False)
    if kind == "error":
        return can.Message(arbitration_id=spec[1], data=spec[2], is_error_frame=True, check=False)
    if kind == "remote":
        return can.Message(arbitration_id=spec[1], is_remote_frame=True, dlc=spec[3] * 8, check=False)
    if kind == "cell":
        m = enc.encode_torque_cell(spec[1] / 9.55, spec[2])
    elif kind == "status":
        m = enc.encode_dyno_status(spec[1], spec[2], 0)
    else:
        m = enc.encode_control_request(spec[1], spec[2])
    if spec[3]:  # corrupt one bit of the payload
        d = bytearray(m.data)
        d[len(d) // 2] ^= 0x10
        m.data = d
    return m


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), per_tick=st.integers(1, 40),
       gaps=st.lists(st.integers(0, 30), min_size=1, max_size=20), autostart=st.booleans())
def test_fuzzed_frames_never_escape_and_are_counted(seed, per_tick, gaps, autostart):
    rnd = random.Random(seed)
    specs = [draw_spec(rnd) for _ in range(FRAMES_PER_EXAMPLE)]
    cfg = Config(can=CanConfig(interface="virtual", channel="fuzz", rate_check_factor=3.0))
    feeder = can.Bus(interface="virtual", channel="fuzz-" + str(id(specs)), receive_own_messages=False)
    bus = can.Bus(interface="virtual", channel="fuzz-" + str(id(specs)), receive_own_messages=False)
    try:
        codec = Codec(cfg.can)
        enc = Codec(cfg.can)
        d = Daemon(cfg, bus, codec, autostart=autostart)
        d._measure_compute = False
        now = 1_000_000_000
        d.start(now)
        lim = cfg.controller.limits
        sent = 0
        i = 0
        g = 0
        while i < len(specs):
            for spec in specs[i:i + per_tick]:
                m = build(spec, enc)
                m.timestamp = now * 1e-9
                feeder.send(m)
                sent += 1
            i += per_tick
            now += 1_000_000 * (1 + gaps[g % len(gaps)] // 10)  # mostly 1 ms, sometimes a gap of several periods
            g += 1
            state = d.tick(now)
            u = codec.messages["DynoCommand"].decode(d.last_command.data)["DC_U"]
            assert math.isfinite(u) and lim.u_min <= u <= lim.u_max
            if state != State.RUNNING:
                assert u == lim.safe_u
            while feeder.recv(0) is not None:  # the daemon's own frames, not for us
                pass
        for _ in range(5):  # drain anything left
            now += 1_000_000
            d.tick(now)
        rs = codec.rx_stats()
        assert rs.accepted + rs.rejected == sent, (rs.as_dict(), sent)
        TOTAL["frames"] += sent
    finally:
        feeder.shutdown()
        bus.shutdown()


def test_fuzz_volume():
    """Runs after the fuzz test in file order: the property test really pushed >= 10^5 frames through."""
    assert TOTAL["frames"] >= 100_000, TOTAL
