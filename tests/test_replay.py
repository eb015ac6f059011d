"""Golden replay of a recorded demo run (emulator + daemon over the loopback hub, raw CAN log from the logger):
bit-exact with the recorded config, a nonzero what-if with another; BLF and ASC."""

import json
import subprocess
import sys

import pytest

from twoproc import HUB_STALE_MS, RT_OK

from vvdyno_rt.cli import main


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    out = {}
    for ext in ("blf", "asc"):
        db = d / f"run-{ext}.sqlite"
        log = d / f"run.{ext}"
        # without SCHED_FIFO (a normal user) the hub pair's staleness limit scales as in tests/twoproc.py
        slack = [] if RT_OK else ["--set", f"supervisor.stale_ms={HUB_STALE_MS}"]
        cp = subprocess.run([sys.executable, "-m", "vvdyno_rt", "demo", "--duration", "4", "--cycle", "us06",
                             "--db", str(db), "--raw-log", str(log), "--json", *slack], capture_output=True, text=True,
                            timeout=180)
        assert cp.returncode == 0, cp.stderr[-3000:]
        out[ext] = (db, log, json.loads(cp.stdout))
    return out


@pytest.mark.parametrize("ext", ["blf", "asc"])
def test_replay_is_bit_exact_with_the_recorded_config(recorded, ext, capsys):
    db, log, demo = recorded[ext]
    rc = main(["replay", str(log), "--from-run", str(db), "--json"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 0, res
    assert res["bit_exact"] and res["payload_exact"] and res["mismatches"] == 0
    assert res["running_ticks"] > 2000  # it really replayed a closed loop
    assert res["compared"] >= demo["running_steps"]


def test_changed_config_reports_the_difference(recorded, capsys):
    db, log, _ = recorded["blf"]
    rc = main(["replay", str(log), "--from-run", str(db), "--set", "controller.feedback.omega_n_rad_s=40", "--json"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 1
    assert not res["bit_exact"] and res["max_abs_du"] > 1e-3 and res["rms_du"] > 0
    assert res["first_divergence_s"] is not None and res["first_divergence_s"] >= 0


def test_missing_or_foreign_log_exits_2(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nope.blf")]) == 2
    assert "no such CAN log" in capsys.readouterr().err
    import can

    foreign = tmp_path / "foreign.asc"
    with can.Logger(str(foreign)) as w:
        w.on_message_received(can.Message(arbitration_id=0x123, data=b"\x01\x02", timestamp=1.0))
    assert main(["replay", str(foreign)]) == 2


def test_replay_stays_bit_exact_across_loop_gaps_and_late_ticks():
    """A loop gap (READY for one tick, then a resume that keeps the learned gains and the inversion's model) and
    a tick that would have sent late (the same) are decided by the daemon on the wall clock; the replay makes
    the same decision from the command pattern alone (one enable-off command between enabled ones)."""
    import copy

    from test_daemon import Bench

    from vvdyno_rt.offline.replay import replay

    log: list = []  # can.Message, is_rx set

    def keep(msg, is_rx):
        m = copy.copy(msg)
        m.is_rx = bool(is_rx)
        log.append(m)

    b = Bench("replay-gap", push_frame=keep)
    try:
        for k in range(1500):
            b.w = 100.0 + 0.002 * k  # a slow ramp: the controller's states move
            b.t = b.d.ctl.vehicle.road.torque(b.w) + 3.0
            # tick 1200: 5 ms late before its step (shorter than a stall: READY for the tick, not OVERRUN)
            b.d._late_send_ns = 1 if k == 1200 else 0
            b.d._late_ms = (lambda: 5.0) if k == 1200 else type(b.d)._late_ms.__get__(b.d)
            b.tick(gap_periods=6 if k in (500, 900) else 0)
        assert sum(1 for m in log if m.arbitration_id == 0x011 and not m.data[1] & 0x10) >= 3
    finally:
        b.close()
    res = replay(b.cfg, log)
    assert res.running_ticks > 1400 and res.bit_exact and res.payload_exact, res.as_dict()


def test_replay_of_noise_aware_is_bit_exact_across_held_cell_samples(monkeypatch):
    """noise-aware's interval speed estimator predicts through a held cell sample instead of clamping to it: the
    replay must know which ticks had no new cell frame, as the daemon did (every 7th frame withheld here)."""
    import copy

    from test_daemon import Bench

    from vvdyno_rt.offline.replay import replay

    log: list = []

    def keep(msg, is_rx):
        m = copy.copy(msg)
        m.is_rx = bool(is_rx)
        log.append(m)

    b = Bench("replay-held", layers=("config/paper-rig.yaml", "config/noise-aware.yaml"), push_frame=keep)
    try:
        assert b.d.ctl.speed_est is not None
        for k in range(1500):
            b.w = round((100.0 + 0.004 * k) / 0.0104719755) * 0.0104719755  # a ramp through the 0.1 rpm steps
            b.t = b.d.ctl.vehicle.road.torque(b.w) + 3.0
            b.tick(cell=k % 7 != 3)
        held = b.d.io.ticks_without_cell
        assert held >= 150, held
    finally:
        b.close()
    res = replay(b.cfg, log)
    assert res.running_ticks > 1400 and res.bit_exact and res.payload_exact, res.as_dict()
    # and it is the held samples that needed it: a replay told every tick had a new frame diverges
    import vvdyno_rt.offline.replay as R
    from vvdyno_rt.runtime.tick import Reading

    class EveryTickNew(Reading):
        cell_new = property(lambda self: True, lambda self, v: None)

    monkeypatch.setattr(R, "Reading", EveryTickNew)
    blind = replay(b.cfg, log)
    assert not blind.bit_exact and blind.mismatches > 100, blind.as_dict()
