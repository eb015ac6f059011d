"""Property: whatever arrives (any ID, DLC 0..8 or 64, any payload, error/remote/FD frames,
valid frames with counter games), Codec.check never raises, returns finite SI values or
None, and every rejected frame is counted in exactly one category.

Hypothesis draws the frame *recipe* (kinds, IDs, lengths, payload bytes, a seed); each
example expands it into FRAMES_PER_EXAMPLE frames so that >= 10^5 frames go through the
checker within a few seconds."""

import math
import random
import time

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vvdyno_rt.bus.catalogue import REJECT_CATEGORIES

from vvdyno_rt.bus.codec import Codec

FRAMES_PER_EXAMPLE = 1000
MAX_EXAMPLES = 110  # 110 x 1000 = 1.1e5 frames

OUR_IDS = [0x010, 0x011, 0x018, 0x020, 0x030]

_ids = st.one_of(st.sampled_from(OUR_IDS), st.integers(0, 0x7FF), st.integers(0, 0x1FFFFFFF))
_dlcs = st.one_of(st.integers(0, 8), st.sampled_from([8, 8, 8, 12, 16, 20, 24, 32, 48, 64]))
_frame_recipe = st.tuples(
    st.sampled_from(["valid", "valid", "valid", "dup", "flip", "random", "random", "error", "remote", "fd", "ext"]),
    _ids,
    _dlcs,
    st.binary(min_size=0, max_size=64),
    st.booleans(),
)
TOTAL = {"frames": 0}


def _valid_frame(tx: Codec, rng: random.Random) -> can.Message:
    k = rng.randrange(5)
    x = rng.choice([0.0, 1.0, -1.0, 1e9, -1e9, math.nan, math.inf, rng.uniform(-2e3, 2e3)])
    if k == 0:
        return tx.encode_torque_cell(x, x * 0.7)
    if k == 1:
        return tx.encode_dyno_command(x, rng.random() < 0.5)
    if k == 2:
        return tx.encode_dyno_status(x * 1e5, x, rng.randrange(300))
    if k == 3:
        return tx.encode_controller_status(x, x, rng.randrange(-2, 9), rng.randrange(-5, 300))
    return tx.encode_control_request(rng.random() < 0.5, rng.random() < 0.5)


def _expand(recipes, seed, tx: Codec):
    rng = random.Random(seed)
    frames = []
    for i in range(FRAMES_PER_EXAMPLE):
        kind, aid, dlc, payload, flag = recipes[i % len(recipes)]
        if rng.random() < 0.5:  # vary the recipe so every example covers a wide space
            aid = rng.choice(OUR_IDS) if rng.random() < 0.7 else rng.randrange(0x800)
            payload = bytes(rng.randrange(256) for _ in range(rng.choice((0, 1, 7, 8, 8, 8, 9, 64))))
            dlc = rng.choice((len(payload), len(payload), rng.randrange(9), 64))
        ts = 0.0 if flag else 100.0 + i * rng.choice((1e-3, 1e-5, 0.0, -1e-3))
        if kind == "valid":
            m = _valid_frame(tx, rng)
            r = rng.random()
            if r < 0.1:  # replay an old counter / skip ahead
                for _ in range(rng.randrange(1, 15)):
                    _valid_frame(tx, rng)
            m.timestamp = ts
        elif kind == "dup" and frames:  # the same frame again (repeated counter, or a second copy)
            m = frames[-1]
        elif kind in ("flip", "dup"):
            m = _valid_frame(tx, rng)
            bit = rng.randrange(64)
            m.data[bit // 8] ^= 1 << (bit % 8)
            m.timestamp = ts
        elif kind == "random":
            m = can.Message(arbitration_id=aid & 0x7FF, is_extended_id=False, data=payload, dlc=dlc,
                            check=False, timestamp=ts)
        elif kind == "error":
            m = can.Message(arbitration_id=aid, is_error_frame=True, data=payload[:8], dlc=dlc, check=False)
        elif kind == "remote":
            m = can.Message(arbitration_id=aid & 0x7FF, is_extended_id=False, is_remote_frame=True, dlc=dlc,
                            check=False)
        elif kind == "fd":
            m = can.Message(arbitration_id=aid & 0x7FF, is_extended_id=False, is_fd=True, data=payload, dlc=dlc,
                            check=False, timestamp=ts)
        else:  # extended ID, possibly numerically equal to one of ours
            m = can.Message(arbitration_id=aid, is_extended_id=True, data=payload, dlc=dlc, check=False)
        frames.append(m)
    return frames


@settings(max_examples=MAX_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(recipes=st.lists(_frame_recipe, min_size=1, max_size=20), seed=st.integers(0, 2**32 - 1))
def test_checker_never_raises_and_counts_add_up(recipes, seed):
    rx = Codec()
    tx = Codec()
    frames = _expand(recipes, seed, tx)
    rejected = accepted = 0
    for m in frames:
        r = rx.check(m)  # must not raise
        if r is None:
            rejected += 1
        else:
            accepted += 1
            for v in r.values:
                if isinstance(v, float):
                    assert math.isfinite(v)
    s = rx.rx_stats()
    assert s.rejected == rejected
    assert sum(getattr(s, c) for c in REJECT_CATEGORIES) == rejected
    assert s.accepted == accepted
    assert accepted + rejected == len(frames)
    TOTAL["frames"] += len(frames)


def test_property_volume():
    """Runs after the property test (file order): at least 10^5 frames were checked."""
    t = time.perf_counter()
    if TOTAL["frames"] == 0:  # run on its own: do it here
        test_checker_never_raises_and_counts_add_up()
    assert TOTAL["frames"] >= 100_000, TOTAL
    assert time.perf_counter() - t < 60
