"""Best-effort real-time setup of the RT process: never fatal, every step reported.

``apply(...)`` changes the *calling* process/thread (call it from the RT thread, before helper
threads and after the logger process was started — although SCHED_RESET_ON_FORK keeps children off
SCHED_FIFO anyway) and returns an :class:`RTSetup` that owns the ``/dev/cpu_dma_latency`` handle:
keep it referenced for the life of the process (closing it drops the PM-QoS request).

``probe()`` reports what this machine *would* grant, without changing the current process: it runs
``apply()`` in a short-lived child (``python -m vvdyno_rt.runtime.rtsetup --json``) and adds static facts
(euid, capabilities, RLIMIT_RTPRIO / RLIMIT_MEMLOCK, RT throttling, cgroup, PREEMPT_RT).

Step status: ``granted`` | ``refused`` (with errno text) | ``skipped`` (not requested) |
``unavailable`` (the platform has no such call).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import errno
import gc
import json
import os
import platform
import resource
import struct
import subprocess
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["RTSetup", "RTReport", "StepResult", "apply", "probe", "static_facts"]

GRANTED, REFUSED, SKIPPED, UNAVAILABLE = "granted", "refused", "skipped", "unavailable"

PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30
MCL_CURRENT, MCL_FUTURE = 1, 2
CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23
DMA_LATENCY_PATH = "/dev/cpu_dma_latency"


@dataclass
class StepResult:
    step: str
    status: str  # granted | refused | skipped | unavailable
    detail: str = ""
    errno: int | None = None
    value: object = None  # what was asked for / obtained (priority, cpus, ns, ...)

    @property
    def granted(self) -> bool:
        return self.status == GRANTED


@dataclass
class RTReport:
    steps: list[StepResult] = field(default_factory=list)

    def add(self, step: StepResult) -> StepResult:
        self.steps.append(step)
        return step

    def __getitem__(self, name: str) -> StepResult:
        for s in self.steps:
            if s.step == name:
                return s
        raise KeyError(name)

    @property
    def granted(self) -> list[str]:
        return [s.step for s in self.steps if s.status == GRANTED]

    @property
    def refused(self) -> list[str]:
        return [s.step for s in self.steps if s.status in (REFUSED, UNAVAILABLE)]

    def as_dict(self) -> dict[str, dict]:
        """``{step: {status, detail, errno, value}}`` — JSON-safe, for structlog and the events table."""
        out = {}
        for s in self.steps:
            d = dataclasses.asdict(s)
            d.pop("step")
            if isinstance(d["value"], (set, frozenset, tuple)):
                d["value"] = sorted(d["value"])
            out[s.step] = d
        return out

    def log(self, logger, event: str = "rt_setup") -> None:
        """One structlog line per step (warning for refused), plus a summary line."""
        for s in self.steps:
            meth = logger.warning if s.status in (REFUSED, UNAVAILABLE) else logger.info
            meth(f"{event}.{s.step}", status=s.status, detail=s.detail, errno=s.errno, value=s.value)
        logger.info(event, granted=self.granted, refused=self.refused)


class RTSetup:
    """Result of :func:`apply`: the report plus the resources that must live as long as the process."""

    def __init__(self, report: RTReport, dma_latency_fd: int | None):
        self.report = report
        self._dma_fd = dma_latency_fd

    @property
    def dma_latency_held(self) -> bool:
        return self._dma_fd is not None

    def close(self) -> None:
        """Release the PM-QoS request (normally only at process exit)."""
        fd, self._dma_fd = self._dma_fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass

    def __del__(self):  # the fd would be closed at exit anyway; be explicit
        self.close()

    def __enter__(self) -> RTSetup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _libc():
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    except OSError:
        return None


def _err(e: int) -> str:
    return f"{errno.errorcode.get(e, e)}: {os.strerror(e)}"


def _step_timerslack(libc, ns: int | None) -> StepResult:
    if ns is None:
        return StepResult("timer_slack", SKIPPED, "not requested (timer_slack_ns not set)")
    if libc is None or not hasattr(libc, "prctl"):
        return StepResult("timer_slack", UNAVAILABLE, "libc prctl not available")
    prctl = libc.prctl
    prctl.restype = ctypes.c_int
    L = ctypes.c_ulong
    if prctl(PR_SET_TIMERSLACK, L(int(ns)), L(0), L(0), L(0)) != 0:
        e = ctypes.get_errno()
        return StepResult("timer_slack", REFUSED, _err(e), e, ns)
    got = prctl(PR_GET_TIMERSLACK, L(0), L(0), L(0), L(0))
    return StepResult("timer_slack", GRANTED, f"timer slack now {got} ns", None, got)


def _fifo_refusal_hint(e: int) -> str:
    hints = []
    soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if os.geteuid() != 0:
        hints.append(f"not root, RLIMIT_RTPRIO={soft} (LimitRTPRIO= / CAP_SYS_NICE)")
    cg = _cgroup_rt_runtime()
    if cg is not None and cg == 0:
        hints.append("cgroup cpu.rt_runtime_us=0: RT group scheduling gives this cgroup no RT budget")
    elif e == errno.EPERM and os.geteuid() == 0:
        hints.append("root but refused: RT group scheduling (CONFIG_RT_GROUP_SCHED) in a cgroup without RT budget?")
    return "; ".join(hints)


def _step_fifo(priority: int | None) -> StepResult:
    if priority is None:
        return StepResult("sched_fifo", SKIPPED, "not requested (loop.rt_priority 0 / none)")
    if not hasattr(os, "sched_setscheduler"):
        return StepResult("sched_fifo", UNAVAILABLE, "os.sched_setscheduler not available")
    prio = int(priority)
    policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)  # children start as SCHED_OTHER
    try:
        os.sched_setscheduler(0, policy, os.sched_param(prio))
    except OSError as ex:
        e = ex.errno or 0
        hint = _fifo_refusal_hint(e)
        return StepResult("sched_fifo", REFUSED, _err(e) + (f" ({hint})" if hint else ""), e, prio)
    got = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    return StepResult(
        "sched_fifo",
        GRANTED if got == os.SCHED_FIFO else REFUSED,
        f"policy={got} priority={os.sched_getparam(0).sched_priority} (reset-on-fork)",
        None,
        prio,
    )


def _step_affinity(cpus: Iterable[int] | None) -> StepResult:
    if cpus is None:
        return StepResult("cpu_affinity", SKIPPED, "not requested (loop.cpu_affinity not set: any CPU)")
    if not hasattr(os, "sched_setaffinity"):
        return StepResult("cpu_affinity", UNAVAILABLE, "os.sched_setaffinity not available")
    want = sorted({int(c) for c in cpus})
    try:
        os.sched_setaffinity(0, want)
    except (OSError, ValueError) as ex:
        e = getattr(ex, "errno", None)
        return StepResult("cpu_affinity", REFUSED, _err(e) if e else str(ex), e, want)
    return StepResult("cpu_affinity", GRANTED, f"cpus={sorted(os.sched_getaffinity(0))}", None, want)


def _step_gc(freeze: bool) -> StepResult:
    if not freeze:
        return StepResult("gc_freeze", SKIPPED, "not requested")
    collected = gc.collect()
    gc.freeze()
    gc.disable()
    n = gc.get_freeze_count()
    return StepResult("gc_freeze", GRANTED, f"collected {collected}, froze {n} objects, gc disabled", None, n)


def _step_mlockall(libc, lock: bool) -> StepResult:
    if not lock:
        return StepResult("mlockall", SKIPPED, "not requested (loop.lock_memory false)")
    if libc is None or not hasattr(libc, "mlockall"):
        return StepResult("mlockall", UNAVAILABLE, "libc mlockall not available")
    libc.mlockall.argtypes = [ctypes.c_int]
    libc.mlockall.restype = ctypes.c_int
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        e = ctypes.get_errno()
        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        lim = "infinity" if soft == resource.RLIM_INFINITY else f"{soft} bytes"
        return StepResult("mlockall", REFUSED, f"{_err(e)} (RLIMIT_MEMLOCK={lim}; LimitMEMLOCK=infinity)", e)
    return StepResult("mlockall", GRANTED, "MCL_CURRENT|MCL_FUTURE (new thread stacks are locked too)")


def _step_dma_latency(enable: bool, path: str = DMA_LATENCY_PATH) -> tuple[StepResult, int | None]:
    if not enable:
        return StepResult("cpu_dma_latency", SKIPPED, "not requested (loop.cpu_dma_latency false)"), None
    try:
        fd = os.open(path, os.O_RDWR | getattr(os, "O_CLOEXEC", 0))
    except OSError as ex:
        e = ex.errno or 0
        st = UNAVAILABLE if e == errno.ENOENT else REFUSED
        return StepResult("cpu_dma_latency", st, f"open {path}: {_err(e)}", e), None
    try:
        os.write(fd, struct.pack("=i", 0))
    except OSError as ex:
        os.close(fd)
        e = ex.errno or 0
        return StepResult("cpu_dma_latency", REFUSED, f"write {path}: {_err(e)}", e), None
    detail = f"0 us requested, fd {fd} held open"
    try:  # reading returns the current system-wide target (native s32)
        cur = struct.unpack("=i", os.pread(fd, 4, 0))[0]
        detail += f", system target now {cur} us"
    except OSError:
        pass
    return StepResult("cpu_dma_latency", GRANTED, detail, None, 0), fd


def _step_switchinterval(seconds: float | None) -> StepResult:
    if seconds is None:
        return StepResult("switch_interval", SKIPPED, "not requested: the daemon runs one thread, Python's default switch interval is kept")
    try:
        sys.setswitchinterval(float(seconds))
    except (ValueError, TypeError) as ex:
        return StepResult("switch_interval", REFUSED, str(ex), None, seconds)
    return StepResult("switch_interval", GRANTED, f"{sys.getswitchinterval()} s", None, sys.getswitchinterval())


def _step_thread_stack(nbytes: int | None) -> StepResult:
    if nbytes is None:
        return StepResult("thread_stack", SKIPPED, "not requested: the daemon's loop starts no threads, their stack size is moot")
    import threading

    try:
        threading.stack_size(int(nbytes))
    except (ValueError, RuntimeError) as ex:
        return StepResult("thread_stack", REFUSED, str(ex), None, nbytes)
    return StepResult("thread_stack", GRANTED, f"new threads get {threading.stack_size()} byte stacks", None, nbytes)


def apply(
    *,
    priority: int | None = 80,
    cpus: Iterable[int] | None = None,
    lock_memory: bool = True,
    timer_slack_ns: int | None = 1,
    gc_freeze: bool = True,
    dma_latency: bool = True,
    switch_interval_s: float | None = None,
    thread_stack_bytes: int | None = None,
    dma_latency_path: str = DMA_LATENCY_PATH,
) -> RTSetup:
    """Apply every requested step to the calling process/thread; never raises for a refused step.

    ``priority=None``/``cpus=None``/``lock_memory=False``/... skip a step. Order: timer slack,
    affinity, SCHED_FIFO (with SCHED_RESET_ON_FORK), gc collect/freeze/disable, mlockall (after the
    GC so freed garbage is not locked), /dev/cpu_dma_latency, switch interval.
    ``thread_stack_bytes`` (e.g. 256 KiB) shrinks the stacks of threads created later: with
    MCL_FUTURE each new thread's stack (8 MiB default) is locked in RAM.
    Allocate the process's big buffers (rings, numpy arrays) before calling it."""
    libc = _libc()
    rep = RTReport()
    for name, fn in (
        ("timer_slack", lambda: _step_timerslack(libc, timer_slack_ns)),
        ("cpu_affinity", lambda: _step_affinity(cpus)),
        ("sched_fifo", lambda: _step_fifo(priority)),
        ("gc_freeze", lambda: _step_gc(gc_freeze)),
        ("mlockall", lambda: _step_mlockall(libc, lock_memory)),
    ):
        try:
            rep.add(fn())
        except Exception as ex:  # never fatal, whatever the platform does
            rep.add(StepResult(name, REFUSED, f"unexpected {type(ex).__name__}: {ex}"))
    try:
        dma, fd = _step_dma_latency(dma_latency, dma_latency_path)
    except Exception as ex:
        dma, fd = StepResult("cpu_dma_latency", REFUSED, f"unexpected {type(ex).__name__}: {ex}"), None
    rep.add(dma)
    rep.add(_step_switchinterval(switch_interval_s))
    rep.add(_step_thread_stack(thread_stack_bytes))
    return RTSetup(rep, fd)


# ---------------------------------------------------------------------------------------- probe


def _cgroup_rt_runtime() -> int | None:
    """cpu.rt_runtime_us of this process's cgroup (v1 cpu controller), if RT group scheduling exists."""
    try:
        for line in Path("/proc/self/cgroup").read_text().splitlines():
            _, ctrls, path = line.split(":", 2)
            if "cpu" in ctrls.split(","):
                for base in ("/sys/fs/cgroup/cpu", "/sys/fs/cgroup/cpu,cpuacct"):
                    f = Path(base + path) / "cpu.rt_runtime_us"
                    if f.exists():
                        return int(f.read_text())
    except (OSError, ValueError):
        pass
    return None


def _caps() -> dict[str, bool | None]:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                eff = int(line.split()[1], 16)
                return {"CAP_SYS_NICE": bool(eff >> CAP_SYS_NICE & 1), "CAP_IPC_LOCK": bool(eff >> CAP_IPC_LOCK & 1)}
    except (OSError, ValueError):
        pass
    return {"CAP_SYS_NICE": None, "CAP_IPC_LOCK": None}


def _rlim(which: int) -> str:
    soft, hard = resource.getrlimit(which)
    f = lambda v: "infinity" if v == resource.RLIM_INFINITY else str(v)  # noqa: E731
    return f"{f(soft)}/{f(hard)}"


def static_facts() -> dict[str, object]:
    """Read-only facts about this machine and process relevant to RT (changes nothing)."""
    facts: dict[str, object] = {
        "euid": os.geteuid(),
        "kernel": platform.release(),
        "kernel_version": platform.version(),
        "preempt_rt": Path("/sys/kernel/realtime").exists() or "PREEMPT_RT" in platform.version(),
        "cpus_online": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "rlimit_rtprio": _rlim(resource.RLIMIT_RTPRIO),
        "rlimit_memlock": _rlim(resource.RLIMIT_MEMLOCK),
        "cgroup_rt_runtime_us": _cgroup_rt_runtime(),
        "cpu_dma_latency_exists": os.path.exists(DMA_LATENCY_PATH),
        "cpu_dma_latency_writable": os.access(DMA_LATENCY_PATH, os.W_OK),
        **_caps(),
    }
    try:
        facts["sched_rt_runtime_us"] = int(Path("/proc/sys/kernel/sched_rt_runtime_us").read_text())
    except (OSError, ValueError):
        facts["sched_rt_runtime_us"] = None
    isolated = Path("/sys/devices/system/cpu/isolated")
    facts["isolated_cpus"] = isolated.read_text().strip() if isolated.exists() else None
    return facts


def _package_root() -> str:
    return str(Path(__file__).resolve().parents[2])


def probe(
    *,
    priority: int | None = 80,
    cpus: Iterable[int] | None = None,
    lock_memory: bool = True,
    timer_slack_ns: int | None = 1,
    dma_latency: bool = True,
    timeout_s: float = 10.0,
) -> dict[str, object]:
    """What this machine WOULD grant: ``apply()`` in a short-lived child process, plus :func:`static_facts`.

    Returns ``{"facts": {...}, "steps": {step: {status, detail, errno, value}}, "error": str|None}``.
    The current process is not changed (the child briefly holds /dev/cpu_dma_latency)."""
    args = [sys.executable, "-m", "vvdyno_rt.runtime.rtsetup", "--json"]
    if priority is not None:
        args += ["--priority", str(int(priority))]
    if cpus is not None:
        args += ["--cpus", ",".join(str(int(c)) for c in cpus)]
    if not lock_memory:
        args.append("--no-mlock")
    if timer_slack_ns is None:
        args.append("--no-timerslack")
    if not dma_latency:
        args.append("--no-dma-latency")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (_package_root(), env.get("PYTHONPATH")) if p)
    out: dict[str, object] = {"facts": static_facts(), "steps": {}, "error": None}
    try:
        cp = subprocess.run(args, capture_output=True, text=True, timeout=timeout_s, env=env)
        if cp.returncode != 0:
            out["error"] = f"probe child exited {cp.returncode}: {cp.stderr.strip()[-500:]}"
        else:
            out["steps"] = json.loads(cp.stdout)
    except (OSError, subprocess.SubprocessError, ValueError) as ex:
        out["error"] = f"{type(ex).__name__}: {ex}"
    return out


def _main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="apply best-effort RT setup to this process and print the report")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--priority", type=int, default=None)
    ap.add_argument("--cpus", default=None, help="comma-separated CPU list")
    ap.add_argument("--no-mlock", action="store_true")
    ap.add_argument("--no-timerslack", action="store_true")
    ap.add_argument("--no-dma-latency", action="store_true")
    ap.add_argument("--no-gc", action="store_true")
    a = ap.parse_args(argv)
    setup = apply(
        priority=a.priority,
        cpus=[int(c) for c in a.cpus.split(",")] if a.cpus else None,
        lock_memory=not a.no_mlock,
        timer_slack_ns=None if a.no_timerslack else 1,
        gc_freeze=not a.no_gc,
        dma_latency=not a.no_dma_latency,
    )
    d = setup.report.as_dict()
    if a.json:
        print(json.dumps(d, sort_keys=True))
    else:
        for k, v in d.items():
            print(f"{k:16s} {v['status']:12s} {v['detail']}")
    setup.close()
    return 0


if __name__ == "__main__":
    sys.exit(_main())
