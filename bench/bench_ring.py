"""Producer cost per push (struct.pack_into vs numpy row assignment) and consumer cost per pop batch.

    python bench/bench_ring.py [--n 200000]

Prints JSON (µs). The struct variant is what SampleRing.push does; the numpy variant is the same
ring protocol with ``arr[slot] = values`` in place of ``Struct.pack_into`` (for the record).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import timeit
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vvdyno_rt.telemetry.rundb import SAMPLE_COLUMNS  # noqa: E402
from vvdyno_rt.telemetry.ring import _W_HEAD, _W_TAIL, EventRing, FrameRing, SampleRing  # noqa: E402


def _numpy_push(ring: SampleRing):
    """Same protocol as SampleRing.push, payload written through the numpy view."""
    arr, hdr, cap, mask = ring._arr, ring._hdr, ring.capacity, ring._mask
    state = [hdr[_W_HEAD], hdr[_W_TAIL]]

    def push(values) -> bool:
        h = state[0]
        if h - state[1] >= cap:
            state[1] = hdr[_W_TAIL]
            if h - state[1] >= cap:
                return False
        arr[h & mask] = values
        h += 1
        state[0] = h
        hdr[_W_HEAD] = h
        return True

    return push


def _per_call_us(fn, n: int, repeat: int = 5, setup=None) -> float:
    return min(timeit.repeat(fn, setup=setup or (lambda: None), number=n, repeat=repeat)) / n * 1e6


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=200_000)
    a = ap.parse_args()
    n = a.n
    nf = len(SAMPLE_COLUMNS)
    rec = tuple(float(i) for i in range(nf - 4)) + (math.nan,) * 4
    out: dict = {"fields": nf, "n": n}

    per = n // 5
    cap = 1 << (per - 1).bit_length()  # no push in one timing run overflows (reset between runs)
    r = SampleRing.create(nf, cap)
    r._arr[:] = 0.0  # fault the pages in: measure the push, not the first touch

    def reset():
        r._hdr[_W_HEAD] = r._hdr[_W_TAIL] = 0
        r._head = r._tail = r._tail_cache = 0

    push = r.push
    reset()
    out["push_struct_us"] = round(_per_call_us(lambda: push(rec), per, setup=reset), 3)
    state = {}

    def nreset():
        reset()
        state["push"] = _numpy_push(r)

    nreset()
    out["push_numpy_us"] = round(_per_call_us(lambda: state["push"](rec), per, setup=nreset), 3)
    # and the other order, in case of drift
    out["push_struct_again_us"] = round(_per_call_us(lambda: push(rec), per, setup=reset), 3)
    state.clear()
    reset()
    # full ring: the drop path (re-reads tail once per push)
    small = SampleRing.create(nf, 16)
    for _ in range(16):
        small.push(rec)
    out["push_full_drop_us"] = round(_per_call_us(lambda: small.push(rec), n // 5), 3)
    small.close()

    for batch in (200, 1000, 4096):
        times = []
        for _ in range(20):
            for _ in range(batch):
                push(rec)
            t0 = time.perf_counter()
            rows = r.pop_batch(batch)
            t1 = time.perf_counter()
            rows.tolist()
            t2 = time.perf_counter()
            times.append((t1 - t0, t2 - t0))
        pop = min(t[0] for t in times)
        both = min(t[1] for t in times)
        out[f"pop_batch_{batch}_us"] = round(pop * 1e6, 1)
        out[f"pop_batch_{batch}_plus_tolist_us_per_row"] = round(both / batch * 1e6, 3)
    r.close()

    fr = FrameRing.create(cap)
    fr._mv[256:] = bytes(len(fr._mv) - 256)  # fault in
    data = bytes(range(8))

    def freset():
        fr._hdr[_W_HEAD] = fr._hdr[_W_TAIL] = 0
        fr._head = fr._tail = fr._tail_cache = 0

    out["frame_push_us"] = round(_per_call_us(lambda: fr.push(1.0, 0x123, 8, 8, data), per, setup=freset), 3)
    try:
        import can

        msg = can.Message(arbitration_id=0x123, data=data, timestamp=1.0)
        out["frame_push_message_us"] = round(_per_call_us(lambda: fr.push_message(msg), per, setup=freset), 3)
    except ImportError:
        pass
    freset()
    for _ in range(4096):
        fr.push(1.0, 0x123, 8, 8, data)
    t0 = time.perf_counter()
    fr.pop_batch(4096)
    out["frame_pop_batch_4096_us"] = round((time.perf_counter() - t0) * 1e6, 1)
    fr.close()

    ev = EventRing.create(1 << 14)
    out["event_push_us"] = round(
        _per_call_us(lambda: ev.push(1.234, "warning", "overrun", {"consecutive": 3}), 10_000, 1), 3
    )
    ev.close()
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
