"""Best-effort RT setup: every step reported, nothing raises. Always in a child process, so the
test process is never locked, pinned or made SCHED_FIFO."""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vvdyno_rt.runtime import rtsetup

ROOT = Path(__file__).resolve().parents[1]
STEPS = {"timer_slack", "cpu_affinity", "sched_fifo", "gc_freeze", "mlockall", "cpu_dma_latency", "switch_interval",
         "thread_stack"}
STATUSES = {"granted", "refused", "skipped", "unavailable"}


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def _child(code: str) -> dict:
    cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(), timeout=30)
    assert cp.returncode == 0, cp.stderr
    return json.loads(cp.stdout.strip().splitlines()[-1])


def _check_report(rep: dict) -> None:
    assert set(rep) == STEPS
    for name, s in rep.items():
        assert s["status"] in STATUSES, (name, s)
        if s["status"] == "refused":
            assert s["detail"], name  # a refusal always says why


def test_apply_all_steps_in_child():
    code = (
        "import json, os, gc, sys\n"
        "from vvdyno_rt.runtime import rtsetup\n"
        "cpu = max(os.sched_getaffinity(0))\n"
        "s = rtsetup.apply(priority=10, cpus=[cpu], switch_interval_s=0.001, thread_stack_bytes=256 * 1024)\n"
        "d = s.report.as_dict()\n"
        "d['_check'] = {'gc_enabled': gc.isenabled(), 'affinity': sorted(os.sched_getaffinity(0)),\n"
        "  'policy': os.sched_getscheduler(0), 'held': s.dma_latency_held, 'cpu': cpu,\n"
        "  'switch': sys.getswitchinterval()}\n"
        "print(json.dumps(d))\n"
    )
    rep = _child(code)
    chk = rep.pop("_check")
    _check_report(rep)
    assert rep["gc_freeze"]["status"] == "granted" and chk["gc_enabled"] is False
    assert rep["switch_interval"]["status"] == "granted" and chk["switch"] == pytest.approx(0.001)
    assert rep["thread_stack"]["status"] == "granted"
    if rep["cpu_affinity"]["status"] == "granted":
        assert chk["affinity"] == [chk["cpu"]]
    if rep["sched_fifo"]["status"] == "granted":
        assert chk["policy"] & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_FIFO
    assert chk["held"] == (rep["cpu_dma_latency"]["status"] == "granted")
    if os.geteuid() == 0:  # this machine: root, no RT group scheduling -> everything granted
        assert rep["timer_slack"]["status"] == "granted"


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to an unprivileged user")
def test_refusals_are_reported_not_raised():
    # import everything first: after setuid the interpreter may not read its own stdlib under /root
    code = (
        "import json, os\n"
        "from vvdyno_rt.runtime import rtsetup\n"
        "os.setgroups([]); os.setgid(65534); os.setuid(65534)\n"
        "s = rtsetup.apply(priority=50)\n"
        "print(json.dumps(s.report.as_dict()))\n"
    )
    rep = _child(code)
    _check_report(rep)
    assert rep["sched_fifo"]["status"] == "refused" and rep["sched_fifo"]["errno"] == 1  # EPERM
    assert "EPERM" in rep["sched_fifo"]["detail"]
    if os.path.exists(rtsetup.DMA_LATENCY_PATH):
        assert rep["cpu_dma_latency"]["status"] == "refused" and "EACCES" in rep["cpu_dma_latency"]["detail"]
    assert rep["mlockall"]["status"] in {"granted", "refused"}


def test_skipped_steps():
    code = (
        "import json\nfrom vvdyno_rt.runtime import rtsetup\n"
        "s = rtsetup.apply(priority=None, cpus=None, lock_memory=False, timer_slack_ns=None,"
        " gc_freeze=False, dma_latency=False)\n"
        "print(json.dumps(s.report.as_dict()))\n"
    )
    rep = _child(code)
    assert {k: v["status"] for k, v in rep.items()} == {k: "skipped" for k in STEPS}


def test_cli_json():
    cp = subprocess.run(
        [sys.executable, "-m", "vvdyno_rt.runtime.rtsetup", "--json", "--no-dma-latency", "--no-mlock"],
        capture_output=True, text=True, env=_env(), timeout=30,
    )  # fmt: skip
    assert cp.returncode == 0, cp.stderr
    _check_report(json.loads(cp.stdout))


def test_probe_does_not_change_this_process():
    before = (os.sched_getscheduler(0), os.sched_getaffinity(0), gc.isenabled(), gc.get_freeze_count())
    out = rtsetup.probe(cpus=[0], timeout_s=30)
    after = (os.sched_getscheduler(0), os.sched_getaffinity(0), gc.isenabled(), gc.get_freeze_count())
    assert before == after
    assert out["error"] is None
    _check_report(out["steps"])
    f = out["facts"]
    for k in ("euid", "rlimit_rtprio", "rlimit_memlock", "CAP_SYS_NICE", "CAP_IPC_LOCK", "preempt_rt"):
        assert k in f
    json.dumps(out)  # JSON-safe for `vvdyno-rt check --json`


def test_report_logs_with_structlog():
    import structlog

    rep = rtsetup.RTReport()
    rep.add(rtsetup.StepResult("sched_fifo", "refused", "EPERM: Operation not permitted", 1, 80))
    rep.add(rtsetup.StepResult("gc_freeze", "granted", "froze", None, 3))
    with structlog.testing.capture_logs() as logs:
        rep.log(structlog.get_logger())
    assert [e["event"] for e in logs] == ["rt_setup.sched_fifo", "rt_setup.gc_freeze", "rt_setup"]
    assert logs[0]["log_level"] == "warning" and logs[-1]["refused"] == ["sched_fifo"]
    assert rep["gc_freeze"].granted and rep.granted == ["gc_freeze"]
