"""Single-producer / single-consumer rings in POSIX shared memory (RT process -> logger process).

Layout of a segment (all counters native u64, each on its own 64-byte cache line)::

    [0:64)    header: magic, kind, capacity, record_size, aux (fields / payload bytes), creator pid,
              producer pid, flags (bit 0: producer closed)          written once by the creator
    [64:72)   head       records ever published (producer writes)
    [128:136) tail       records ever consumed  (consumer writes)
    [192:200) overflows  records dropped because the ring was full (producer writes)
    [256:...) capacity x record_size data slots (capacity is a power of two)

Protocol: the producer writes the record into slot ``head % capacity`` and *then* publishes
``head + 1``; the consumer copies slots ``[tail, head)`` out and *then* publishes the new tail. Each
index has exactly one writer, so no locks or atomics beyond an aligned 8-byte store (a memoryview
``cast('Q')`` item store is a single native store; ``struct`` '<Q' may write byte by byte and is not
used for indices). This relies on the CPU keeping stores in program order as x86-64 (TSO) does.

``push`` never blocks and never allocates beyond the call itself: when full the record is dropped and
``overflows`` is incremented. ``produced == consumed + pending`` and, for a consumer that drains
everything, ``received == pushed_attempts - overflows``.

Shared-memory lifetime: the creator owns the segment (``close()`` unlinks it; the creator's
resource_tracker unlinks it if the creator dies). Attaching does *not* register the segment with
the attaching process's resource_tracker (Python < 3.13 does that by default and would unlink the
producer's segment, with a "leaked shared_memory" warning, when the consumer exits).

Producer-side cost (measured, bench/bench_ring.py): ``struct.pack_into`` with a precompiled Struct
≈ 0.3 µs per 19-field record vs ≈ 0.5 µs for a numpy row assignment, so the producer uses struct;
the consumer copies whole batches out with numpy.
"""

from __future__ import annotations

import json
import os
import secrets
import struct
import sys
import time
from multiprocessing import resource_tracker
from multiprocessing.shared_memory import SharedMemory

import numpy as np

__all__ = [
    "EventRing",
    "FLAG_ERROR",
    "FLAG_EXTENDED",
    "FLAG_REMOTE",
    "FLAG_RX",
    "FrameRing",
    "RingError",
    "SampleRing",
]

_MAGIC = int.from_bytes(b"VVDRING1", "little")
_HDR_BYTES = 256
# u64 word indices in the header
_W_MAGIC, _W_KIND, _W_CAP, _W_RSIZE, _W_AUX, _W_CREATOR, _W_PRODUCER, _W_FLAGS = range(8)
_W_HEAD, _W_TAIL, _W_OVF = 8, 16, 24
_F_CLOSED = 1

KIND_SAMPLES, KIND_FRAMES, KIND_EVENTS = 1, 2, 3

FLAG_EXTENDED = 1
FLAG_ERROR = 2
FLAG_REMOTE = 4
FLAG_RX = 8


class RingError(RuntimeError):
    pass


def _pow2(n: int) -> int:
    n = int(n)
    if n < 2:
        raise ValueError("capacity must be >= 2")
    return 1 << (n - 1).bit_length()


def _attach_untracked(name: str) -> SharedMemory:
    """Open an existing segment without registering it with this process's resource_tracker."""
    if sys.version_info >= (3, 13):
        return SharedMemory(name=name, track=False)
    orig = resource_tracker.register
    resource_tracker.register = lambda *a, **k: None  # only during this constructor call
    try:
        return SharedMemory(name=name)
    finally:
        resource_tracker.register = orig


class _Ring:
    """Common machinery. Use :class:`SampleRing`, :class:`FrameRing` or :class:`EventRing`."""

    KIND = 0
    __slots__ = (
        "_shm", "_owner", "_mv", "_hdr", "_data", "name", "capacity", "record_size", "aux",
        "_mask", "_off", "_head", "_tail", "_tail_cache", "_ovf", "_closed",
    )  # fmt: skip

    def __init__(self, shm: SharedMemory, owner: bool):
        self._shm = shm
        self._owner = owner
        self._closed = False
        self._mv = shm.buf
        self._hdr = self._mv[:_HDR_BYTES].cast("Q")
        hdr = self._hdr
        self.name: str = shm.name
        self.capacity: int = hdr[_W_CAP]
        self.record_size: int = hdr[_W_RSIZE]
        self.aux: int = hdr[_W_AUX]
        self._mask = self.capacity - 1
        self._off = _HDR_BYTES
        self._data = self._mv  # producers pack_into the whole buffer at absolute offsets
        self._head = hdr[_W_HEAD]  # producer's local copy of head
        self._tail = hdr[_W_TAIL]  # consumer's local copy of tail
        self._tail_cache = self._tail  # producer's (possibly stale, never ahead) view of tail
        self._ovf = hdr[_W_OVF]

    # -------------------------------------------------------------- creation / attach / cleanup

    @classmethod
    def _create(cls, name: str | None, capacity: int, record_size: int, aux: int):
        cap = _pow2(capacity)
        if name is None:
            name = f"vvd{os.getpid()}_{cls.KIND}_{secrets.token_hex(4)}"
        size = _HDR_BYTES + cap * record_size
        shm = SharedMemory(name=name, create=True, size=size)  # tracked: unlinked if we die
        # fault every page in now (and let mlockall lock them): the RT producer must not take a
        # page fault on its first lap around the ring
        chunk = bytes(min(size, 1 << 20))
        for off in range(0, size, len(chunk)):
            n = min(len(chunk), size - off)
            shm.buf[off : off + n] = chunk[:n]
        hdr = shm.buf[:_HDR_BYTES].cast("Q")
        try:
            for i in range(len(hdr)):
                hdr[i] = 0
            hdr[_W_KIND] = cls.KIND
            hdr[_W_CAP] = cap
            hdr[_W_RSIZE] = record_size
            hdr[_W_AUX] = aux
            hdr[_W_CREATOR] = os.getpid()
            hdr[_W_PRODUCER] = os.getpid()
            hdr[_W_MAGIC] = _MAGIC  # last: an attacher sees a complete header or none
        finally:
            hdr.release()
        return cls(shm, owner=True)

    @classmethod
    def attach(cls, name: str, timeout_s: float = 0.0):
        """Attach to an existing ring by name (waits up to ``timeout_s`` for it to appear)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                shm = _attach_untracked(name)
            except FileNotFoundError:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.005)
                continue
            except ValueError:  # exists but not sized yet (creator between shm_open and ftruncate)
                if time.monotonic() >= deadline:
                    raise RingError(f"ring {name!r} exists but is empty") from None
                time.sleep(0.005)
                continue
            if shm.size >= _HDR_BYTES:
                magic, kind = struct.unpack_from("=QQ", shm.buf, 0)
                if magic == _MAGIC:
                    if kind != cls.KIND:
                        shm.close()
                        raise RingError(f"ring {name!r} is kind {kind}, not {cls.__name__}")
                    return cls(shm, owner=False)
            shm.close()
            if time.monotonic() >= deadline:
                raise RingError(f"ring {name!r} exists but is not initialised")
            time.sleep(0.005)

    def close(self) -> None:
        """Detach; the creator also unlinks the segment (attached consumers keep their mapping)."""
        if self._closed:
            return
        self._closed = True
        self._release_views()
        self._hdr.release()
        self._data = None
        self._mv = None
        try:
            self._shm.close()
        except BufferError:  # a view still exported somewhere: leave the mapping to process exit
            pass
        if self._owner:
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass

    def _release_views(self) -> None:  # subclasses drop numpy views here
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------------------- counters

    @property
    def owner(self) -> bool:
        return self._owner

    @property
    def produced(self) -> int:
        """Records published so far (shared head)."""
        return self._hdr[_W_HEAD]

    @property
    def consumed(self) -> int:
        return self._hdr[_W_TAIL]

    @property
    def overflows(self) -> int:
        """Records dropped by the producer because the ring was full."""
        return self._hdr[_W_OVF]

    def pending(self) -> int:
        return self._hdr[_W_HEAD] - self._hdr[_W_TAIL]

    @property
    def producer_pid(self) -> int:
        return self._hdr[_W_PRODUCER]

    def claim_producer(self) -> None:
        """Called by a process that attached to produce (records its pid, resyncs local indices)."""
        self._hdr[_W_PRODUCER] = os.getpid()
        self._head = self._hdr[_W_HEAD]
        self._ovf = self._hdr[_W_OVF]
        self._tail_cache = self._hdr[_W_TAIL]

    def mark_closed(self) -> None:
        """Producer: no more records will come (the consumer may stop once it drained)."""
        self._hdr[_W_FLAGS] = self._hdr[_W_FLAGS] | _F_CLOSED

    @property
    def producer_closed(self) -> bool:
        return bool(self._hdr[_W_FLAGS] & _F_CLOSED)

    def producer_alive(self) -> bool:
        pid = self._hdr[_W_PRODUCER]
        if pid == os.getpid():
            return True
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    # ------------------------------------------------------------------------------ internals

    def _drop(self) -> bool:
        self._ovf += 1
        self._hdr[_W_OVF] = self._ovf
        return False

    def _take(self, max_n: int) -> tuple[int, int, int]:
        """Consumer: (tail, n, first) for up to max_n pending records; ``first`` records are
        contiguous from slot tail % cap, the remaining ``n - first`` start at slot 0."""
        t = self._tail
        n = self._hdr[_W_HEAD] - t
        if n > max_n:
            n = max_n
        if n <= 0:
            return t, 0, 0
        s = t & self._mask
        first = min(n, self.capacity - s)
        return t, n, first

    def _bytes(self, t: int, n: int, first: int) -> bytes:
        rs, off = self.record_size, self._off
        s = (t & self._mask) * rs + off
        b = self._mv[s : s + first * rs].tobytes()
        if n > first:
            b += self._mv[off : off + (n - first) * rs].tobytes()
        return b

    def _commit(self, t: int, n: int) -> None:
        t += n
        self._tail = t
        self._hdr[_W_TAIL] = t


class SampleRing(_Ring):
    """Fixed records of ``nfields`` float64 (one slot per SAMPLE_COLUMNS entry; NaN for NULL)."""

    KIND = KIND_SAMPLES
    __slots__ = ("nfields", "_pack", "_arr")

    def __init__(self, shm: SharedMemory, owner: bool):
        super().__init__(shm, owner)
        self.nfields = self.aux
        self._pack = struct.Struct(f"<{self.nfields}d").pack_into
        self._arr = np.frombuffer(
            shm.buf, dtype=np.float64, count=self.capacity * self.nfields, offset=_HDR_BYTES
        ).reshape(self.capacity, self.nfields)

    @classmethod
    def create(cls, nfields: int, capacity: int = 1 << 16, name: str | None = None) -> SampleRing:
        """``capacity`` is rounded up to a power of two (65536 records = 65 s at 1 kHz)."""
        return cls._create(name, capacity, 8 * int(nfields), int(nfields))

    def _release_views(self) -> None:
        self._arr = None
        self._pack = None

    def push(self, values) -> bool:
        """Producer: copy one record (a tuple/list of exactly ``nfields`` numbers). Never blocks;
        returns False (and counts an overflow) when the ring is full."""
        h = self._head
        if h - self._tail_cache >= self.capacity:
            self._tail_cache = self._hdr[_W_TAIL]
            if h - self._tail_cache >= self.capacity:
                return self._drop()
        self._pack(self._data, self._off + (h & self._mask) * self.record_size, *values)
        h += 1
        self._head = h
        self._hdr[_W_HEAD] = h  # publish after the data
        return True

    def pop_batch(self, max_n: int = 4096) -> np.ndarray:
        """Consumer: up to ``max_n`` records as a new (n, nfields) float64 array (copied out
        before the slots are released to the producer)."""
        t, n, first = self._take(max_n)
        out = np.empty((n, self.nfields), dtype=np.float64)
        if n:
            s = t & self._mask
            out[:first] = self._arr[s : s + first]
            if n > first:
                out[first:] = self._arr[: n - first]
            self._commit(t, n)
        return out


_FRAME = struct.Struct("<dIBB8s2x")  # timestamp, arbitration_id, flags, dlc, data[8] -> 24 bytes


class FrameRing(_Ring):
    """Raw classic CAN frames: (timestamp_s, arbitration_id, flags, dlc, data[8]).

    ``flags``: FLAG_EXTENDED | FLAG_ERROR | FLAG_REMOTE | FLAG_RX (clear = transmitted by us)."""

    KIND = KIND_FRAMES
    __slots__ = ("_pack",)

    def __init__(self, shm: SharedMemory, owner: bool):
        super().__init__(shm, owner)
        self._pack = _FRAME.pack_into

    @classmethod
    def create(cls, capacity: int = 1 << 16, name: str | None = None) -> FrameRing:
        return cls._create(name, capacity, _FRAME.size, 0)

    def _release_views(self) -> None:
        self._pack = None

    def push(self, timestamp: float, arbitration_id: int, flags: int, dlc: int, data) -> bool:
        """Producer: one frame (``data`` bytes-like, at most 8 bytes used). Never blocks."""
        h = self._head
        if h - self._tail_cache >= self.capacity:
            self._tail_cache = self._hdr[_W_TAIL]
            if h - self._tail_cache >= self.capacity:
                return self._drop()
        self._pack(self._data, self._off + (h & self._mask) * 24, timestamp, arbitration_id, flags, dlc, data)
        h += 1
        self._head = h
        self._hdr[_W_HEAD] = h
        return True

    def push_message(self, msg, is_rx: bool | None = None) -> bool:
        """Producer: a python-can ``Message`` (``is_rx`` overrides ``msg.is_rx``). A frame built for
        sending has timestamp 0.0: it is stamped with ``time.time()`` (the clock SocketCAN RX stamps use)."""
        flags = (
            (FLAG_EXTENDED if msg.is_extended_id else 0)
            | (FLAG_ERROR if msg.is_error_frame else 0)
            | (FLAG_REMOTE if msg.is_remote_frame else 0)
            | (FLAG_RX if (msg.is_rx if is_rx is None else is_rx) else 0)
        )
        return self.push(msg.timestamp or time.time(), msg.arbitration_id, flags, msg.dlc, bytes(msg.data or b""))

    def pop_batch(self, max_n: int = 4096) -> list[tuple[float, int, int, int, bytes]]:
        """Consumer: up to ``max_n`` frames as (timestamp, arbitration_id, flags, dlc, data[:dlc])."""
        t, n, first = self._take(max_n)
        if not n:
            return []
        raw = self._bytes(t, n, first)
        self._commit(t, n)
        return [(ts, aid, fl, dlc, d[: min(dlc, 8)]) for ts, aid, fl, dlc, d in _FRAME.iter_unpack(raw)]

    @staticmethod
    def to_message(row, channel=None):
        """A consumer-side python-can ``Message`` for one popped row."""
        import can

        ts, aid, fl, dlc, data = row
        return can.Message(
            timestamp=ts,
            arbitration_id=aid,
            is_extended_id=bool(fl & FLAG_EXTENDED),
            is_error_frame=bool(fl & FLAG_ERROR),
            is_remote_frame=bool(fl & FLAG_REMOTE),
            is_rx=bool(fl & FLAG_RX),
            dlc=dlc,
            data=None if fl & FLAG_REMOTE else data,
            channel=channel,
            check=False,
        )


_EV_LEN = struct.Struct("<I")


class EventRing(_Ring):
    """Rare event records (t_s, level, event, detail dict) as fixed-size JSON slots.

    Encoding happens in the producer (json.dumps, a few µs: events are rare); a record larger than
    the slot keeps t_s/level/event and replaces detail by a truncated repr."""

    KIND = KIND_EVENTS
    __slots__ = ("_payload",)

    def __init__(self, shm: SharedMemory, owner: bool):
        super().__init__(shm, owner)
        self._payload = self.record_size - _EV_LEN.size

    @classmethod
    def create(cls, capacity: int = 1024, slot_bytes: int = 1024, name: str | None = None) -> EventRing:
        slot_bytes = max(64, (int(slot_bytes) + 7) // 8 * 8)
        return cls._create(name, capacity, slot_bytes, 0)

    def push(self, t_s: float, level: str, event: str, detail: dict | None = None) -> bool:
        h = self._head
        if h - self._tail_cache >= self.capacity:
            self._tail_cache = self._hdr[_W_TAIL]
            if h - self._tail_cache >= self.capacity:
                return self._drop()
        b = json.dumps([t_s, level, event, detail or {}], default=str, separators=(",", ":")).encode()
        if len(b) > self._payload:
            keep = max(16, self._payload - 64 - len(level) - len(event))
            short = {"truncated": True, "repr": repr(detail)[:keep]}
            b = json.dumps([t_s, level, event, short], default=str, separators=(",", ":")).encode()
            while len(b) > self._payload:  # pathological (non-ASCII escapes): cut until it fits
                short["repr"] = short["repr"][: len(short["repr"]) // 2]
                b = json.dumps([t_s, level, event[:64], short], separators=(",", ":")).encode()
        off = self._off + (h & self._mask) * self.record_size
        _EV_LEN.pack_into(self._data, off, len(b))
        self._data[off + 4 : off + 4 + len(b)] = b
        h += 1
        self._head = h
        self._hdr[_W_HEAD] = h
        return True

    def pop_batch(self, max_n: int = 256) -> list[tuple[float, str, str, dict]]:
        t, n, first = self._take(max_n)
        if not n:
            return []
        raw = self._bytes(t, n, first)
        self._commit(t, n)
        out = []
        rs = self.record_size
        for i in range(n):
            (ln,) = _EV_LEN.unpack_from(raw, i * rs)
            try:
                t_s, level, event, detail = json.loads(raw[i * rs + 4 : i * rs + 4 + ln])
            except (ValueError, TypeError):
                t_s, level, event, detail = float("nan"), "error", "event_decode_failed", {}
            out.append((t_s, level, event, detail))
        return out
