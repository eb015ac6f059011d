"""Fuzz the daemon's receive -> decode -> supervise -> command path with >= 10^5 generated frames (any ID,
DLC, payload, timing, error and remote frames, mixed with valid traffic): no exception escapes, every frame
is accounted for (accepted or counted as rejected), the command stays finite and within limits, and it is the
safe value whenever the supervisor is not RUNNING."""

import math
import random

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.config import Config
from vvdyno_rt.runtime.daemon import Daemon
from vvdyno_rt.runtime.supervisor import State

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
    _fuzz(Config(can=CanConfig(interface="virtual", channel="fuzz", rate_check_factor=3.0)), seed, per_tick, gaps,
          autostart)


@pytest.mark.parametrize("layers", [(), ("config/paper-rig.yaml", "config/noise-aware.yaml")],
                         ids=["default", "noise-aware"])
@settings(max_examples=8, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), junk_per_tick=st.integers(0, 12))
def test_junk_on_the_bus_of_a_running_loop_is_counted_and_the_loop_keeps_running(layers, seed, junk_per_tick):
    """The fuzz above rarely lets the supervisor reach RUNNING (its forged cells and requests fault or disable it),
    so the controllers themselves are exercised here: a healthy torque cell (a speed walking through the encoder's
    0.1 rpm steps, the road's torque plus noise) and DynoStatus, with another node's traffic between them every tick
    (any ID but ours, any DLC and payload; bad frames on our IDs are the E2E fault's business, tested above and in
    test_supervisor). Every frame is counted, the loop reaches RUNNING and stays there, the command is finite and
    within limits throughout (noise-aware: the interval estimator on a walking, quantized speed)."""
    from vvdyno_rt.config import load_config

    can_cfg = CanConfig(interface="virtual", channel="fuzz-run", rate_check_factor=None)
    cfg = load_config(list(layers)).model_copy(update={"can": can_cfg}) if layers else Config(can=can_cfg)
    rnd = random.Random(seed)
    feeder = can.Bus(interface="virtual", channel=f"fuzz-run-{seed}-{junk_per_tick}-{len(layers)}",
                     receive_own_messages=False)
    bus = can.Bus(interface="virtual", channel=f"fuzz-run-{seed}-{junk_per_tick}-{len(layers)}",
                  receive_own_messages=False)
    try:
        codec, enc = Codec(cfg.can), Codec(cfg.can)
        d = Daemon(cfg, bus, codec, autostart=True)
        d._measure_compute = False
        now = 1_000_000_000
        d.start(now)
        lim = cfg.controller.limits
        r_step = 0.1 * math.pi / 30.0
        w, sent_junk, running = 100.0, 0, 0
        n = 1200
        for k in range(n):
            w += rnd.gauss(0.0, 0.004)
            wq = round(w / r_step) * r_step
            msgs = [enc.encode_torque_cell(wq, d.ctl.vehicle.road.torque(wq) + 5.0 + rnd.gauss(0.0, 0.3))]
            if k % 10 == 0:
                msgs.append(enc.encode_dyno_status(1.45e7, 0.0, 0))
            for _ in range(junk_per_tick):  # another node's traffic: any ID but ours, any DLC and payload
                aid = rnd.choice([rnd.randrange(0x800), rnd.randrange(0x800, 0x20000000)])
                while aid in OUR_IDS:
                    aid = rnd.randrange(0x800)
                msgs.append(build(("raw", aid, rnd.randbytes(rnd.randrange(9)), False), enc))
                sent_junk += 1
            for m in msgs:
                m.timestamp = now * 1e-9
                feeder.send(m)
            now += 1_000_000
            state = d.tick(now)
            u = codec.messages["DynoCommand"].decode(d.last_command.data)["DC_U"]
            assert math.isfinite(u) and lim.u_min <= u <= lim.u_max
            if state == State.RUNNING:
                running += 1
            else:
                assert u == lim.safe_u
            while feeder.recv(0) is not None:
                pass
        rs = codec.rx_stats()
        assert rs.accepted + rs.rejected == n + (n + 9) // 10 + sent_junk, (rs.as_dict(), sent_junk)
        assert running > 0.8 * n, (running, d.sup.fault, d.sup.fault_detail)
        assert d.sup.state == State.RUNNING
    finally:
        feeder.shutdown()
        bus.shutdown()


def _fuzz(cfg, seed, per_tick, gaps, autostart):
    rnd = random.Random(seed)
    specs = [draw_spec(rnd) for _ in range(FRAMES_PER_EXAMPLE)]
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
