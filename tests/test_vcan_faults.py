"""Real SocketCAN (vcan0): can-utils interop and fault injection against the emulator + daemon processes.

One scenario per test keeps the process starts few (each costs ~20x more inside the QEMU guest). Every fault
is followed by a ControlRequest reset back to RUNNING, so one run covers them all; the time from each
injection to the first safe DynoCommand (U = 0, enable off) is measured on the probe's clock and printed.
"""

from __future__ import annotations

import math
import shutil
import signal
import subprocess
import threading
import time

import can
import cantools
import pytest

from twoproc import IN_GUEST, Probe, Rig, control_key_file, diagnose, finish, kill_spawned, pair
from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.bus.catalogue import default_dbc_path
from vvdyno_rt.bus.config import CanConfig
from vvdyno_rt.runtime.supervisor import State

pytestmark = pytest.mark.vcan
FAULT, RUNNING = int(State.FAULT), int(State.RUNNING)


@pytest.fixture(autouse=True)
def _no_leftovers():
    yield
    kill_spawned()


@pytest.fixture
def rig(vcan_channel, tmp_path):
    rate = 100.0 if IN_GUEST else 1000.0
    # staleness limit: 4 periods natively (safe within 5 periods of the last frame); in the QEMU guest (TCG,
    # its vCPUs are host threads) process starts stall the loop for tens of ms, and with a CPU hog on the 2-core
    # host the guest's emulator and daemon both starve for 100-230 ms during the flood of step 5 (seen in CI on
    # 2026-12-16: a 224 ms gap faulted STALE_SENSOR under 200 ms): 50 periods (500 ms) there. What is tested
    # is that a silent cell faults and a flood does not; how fast is reported (times) and measured in bench/
    stale_ms = (50.0 if IN_GUEST else 4.0) * 1000.0 / rate
    # kernel filters off: the flood of unknown IDs reaches the daemon and must be counted there
    # the E2E limit (10 errors in the window) is a rate: at 100 Hz a 0.1 s window leaks one error a period, as
    # much as a second sender at the nominal rate adds, so the window scales with the period like stale_ms
    e2e_window_s = 0.1 * 1000.0 / rate
    # ControlRequests are authenticated (the Probe signs with the rig's key file) and the enable expires unless
    # refreshed (the Probe's refresher sends one every 100 ms); in the guest a TCG stall of the probe's thread
    # is wall time, so the enable timeout is 2 s there (within its protective bound, 5 s).
    # Resets are accepted only below supervisor.reset_max_speed_rpm, but the emulator's driver keeps the shaft
    # at US06 speed while the dyno sits at U = 0: this test resets after each fault's cause is gone, so the
    # reset speed limit is lifted here (acknowledged); the speed rule is tested in test_supervisor.py.
    return Rig("socketcan", vcan_channel, rate_hz=rate, stale_ms=stale_ms, key_file=control_key_file(tmp_path),
               extra=["can.kernel_filters=false", f"supervisor.e2e_window_s={e2e_window_s}",
                      f"supervisor.enable_timeout_ms={2000.0 if IN_GUEST else 500.0}",
                      "supervisor.reset_max_speed_rpm=12000", "supervisor.unsafe_acknowledge=[reset_max_speed_rpm]"])


class LastFrame:
    """The newest frame on one ID, read by a thread (the Probe filters out the cell's frames)."""

    def __init__(self, rig: Rig, frame_id: int) -> None:
        self.bus = rig.open_bus([frame_id])
        self.frame_id = frame_id
        self.last: can.Message | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.bus.recv(0.05)
            except Exception:  # noqa: BLE001 - bus gone (link down in step 4, teardown)
                time.sleep(0.01)
                continue
            if m is not None and m.arbitration_id == self.frame_id and not m.is_error_frame:
                self.last = m

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.bus.shutdown()


def need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.fail(f"{tool} (can-utils) is not installed: run tests/harness/install-guest-deps.sh")
    return path


def cansend(channel: str, msg: can.Message) -> None:
    frame = f"{msg.arbitration_id:03X}#{bytes(msg.data).hex().upper()}"
    subprocess.run([need("cansend"), channel, frame], check=True, timeout=30)


def safe_after(probe: Probe, t0: float, timeout: float) -> float | None:
    """Seconds from t0 to the first DynoCommand with U = 0 and enable off (probe clock)."""
    end = time.monotonic() + timeout
    while True:  # looks at least once, also with timeout 0
        msg = probe.codec.messages["DynoCommand"]
        for t, m in probe.of("DynoCommand"):
            if t >= t0:  # decode only the frames after t0 (decoding all of them is slow in the guest)
                d = msg.decode(m.data, decode_choices=False)
                if d["DC_Enable"] == 0 and d["DC_U"] == 0.0:
                    return t - t0
        if time.monotonic() >= end:
            return None
        time.sleep(0.01)


def assert_running(probe: Probe, what: str, tmp_path) -> None:
    assert probe.controller_state() == RUNNING, f"{what}: not RUNNING\n{diagnose(tmp_path, probe)}"


def reset_to_running(probe: Probe, timeout: float, tmp_path) -> None:
    """Enable (kept refreshed by the probe) and, while FAULT, an authenticated reset pulse; a reset is refused
    (an event) while the fault's cause persists (e.g. the E2E error bucket still draining after a second
    sender), so it is repeated until RUNNING or the timeout."""
    probe.keep_enabled(True)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if probe.controller_state() == FAULT:
            probe.reset_fault()
        if probe.wait_state(RUNNING, min(1.0, max(0.0, end - time.monotonic()))):
            return
    assert probe.controller_state() == RUNNING, f"no RUNNING after reset\n{diagnose(tmp_path, probe)}"


def test_interop_and_faults_on_vcan(rig, tmp_path, capsys):
    ch = rig.channel
    slow = 20.0 if IN_GUEST else 1.0  # sleeps scale with the guest's speed
    # waits for an event are bounded well inside the guest's 720 s budget (each takes < 1 s there, process
    # starts ~30 s): a step that never happens fails here with its message instead of the guest timing out
    ev = 60.0 if IN_GUEST else 10.0
    dump = tmp_path / "candump.log"
    dumper = subprocess.Popen([need("candump"), "-L", ch], stdout=open(dump, "w"), stderr=subprocess.DEVNULL)  # noqa: SIM115
    probe = Probe(rig)
    cell_watch = LastFrame(rig, Codec(CanConfig()).messages["TorqueCell"].frame_id)
    times: dict[str, float | None] = {}
    try:
        truth = tmp_path / "truth.sqlite"
        pr = pair(tmp_path, ["emulate", *rig.sets(), *rig.bus_args(), "--cycle", "udds", "--truth", str(truth)],
                  ["run", *rig.sets(), *rig.bus_args(), "--db", str(tmp_path / "run.sqlite"), "--json"])
        emu, dmn = pr.emulator, pr.daemon
        assert probe.wait_state(int(State.READY), 5 * ev) or probe.controller_state() is not None
        reset_to_running(probe, ev, tmp_path)  # enable via ControlRequest (no --autostart here)
        # waits below count the daemon's ticks (its DynoCommands), not seconds: the guest's daemon keeps its
        # period, where a sleep scaled for the guest's slowest moment wasted a minute of this test
        assert probe.ticks(100, ev), diagnose(tmp_path, probe)
        cod = Codec(CanConfig(interface="socketcan", channel=ch))

        # 1. cansend: a TorqueCell frame with a bad CRC (counted, rejected; one is not enough to fault)
        good = cod.encode_torque_cell(30.0, 10.0)
        bad = bytearray(good.data)
        bad[0] ^= 0x5A
        cansend(ch, can.Message(arbitration_id=good.arbitration_id, data=bytes(bad), is_extended_id=False))
        assert probe.ticks(50, ev), diagnose(tmp_path, probe)
        assert_running(probe, "after one bad-CRC frame", tmp_path)

        # 2. a second sender on the TorqueCell ID: a stream with its own counter, three frames a period, kept
        # up (as a real second device would be) until the daemon's safe command shows or a timeout. A fixed
        # burst is not enough: in a slow guest its frames spread over more time than the E2E window.
        t_second = time.monotonic()
        times["second_sender_to_safe_s"] = None
        end = t_second + ev
        while time.monotonic() < end and times["second_sender_to_safe_s"] is None:
            for _ in range(3):
                probe.send(cod.encode_torque_cell(30.0, 10.0))
                time.sleep(rig.dt / 3)
            times["second_sender_to_safe_s"] = safe_after(probe, t_second, 0.0)
        if times["second_sender_to_safe_s"] is None:
            times["second_sender_to_safe_s"] = safe_after(probe, t_second, 1.0 * slow)
        if probe.controller_state() == FAULT:
            reset_to_running(probe, ev, tmp_path)
        assert probe.ticks(50, ev), diagnose(tmp_path, probe)

        # 3. the torque cell goes silent: safe command within 5 periods of the staleness limit
        t_mute = time.monotonic()
        emu.send_signal(signal.SIGUSR1)
        assert probe.wait_state(FAULT, ev), f"the silent torque cell did not fault the daemon\n{diagnose(tmp_path, probe)}"
        times["sensor_stop_to_safe_s"] = safe_after(probe, t_mute, ev)
        # ... and, with the cell silent, cansend the cell's own last frame again, several times: a repeated
        # counter, each one. (Not a frame of our own codec: its counter equals the emulator's last one 1 time in
        # 16, and the same counter with other contents is -- rightly -- a second sender, not a repetition: the CI
        # run of 2026-12-16 saw repeated_counter 0.) Step 2's frames ended seconds before the mute, so the last
        # TorqueCell frame cell_watch saw is the emulator's, which the daemon accepted. Had cell_watch missed the
        # emulator's newest frames, the first replay would continue the sequence and the rest repeat it.
        last_cell = cell_watch.last
        assert last_cell is not None, f"no TorqueCell frame seen\n{diagnose(tmp_path, probe)}"
        replay = can.Message(arbitration_id=last_cell.arbitration_id, data=bytes(last_cell.data), is_extended_id=False)
        n_replay = 4
        for _ in range(n_replay):
            cansend(ch, replay)
        assert probe.ticks(30, ev), diagnose(tmp_path, probe)  # FAULT: the daemon sends its safe command each tick
        emu.send_signal(signal.SIGUSR1)
        assert probe.ticks(30, ev), diagnose(tmp_path, probe)
        reset_to_running(probe, ev, tmp_path)

        # 4. the interface goes down and comes back: fault, no crash, recovery after reset
        t_down = time.monotonic()
        subprocess.run(["ip", "link", "set", ch, "down"], check=True)
        time.sleep(1.0 if IN_GUEST else 0.3)  # no frame can show the daemon's ticks now: 100 (30) of them
        subprocess.run(["ip", "link", "set", ch, "up"], check=True)
        assert probe.wait_state(FAULT, ev), f"link down did not fault the daemon\n{diagnose(tmp_path, probe)}"
        # no frame leaves while the link is down (the drive's own 10 ms timeout stops the dyno): the
        # reaction is read from the daemon's fault event below, on the shared monotonic clock
        t_down_mono = t_down
        assert dmn.poll() is None and emu.poll() is None, f"a process died on link down\n{diagnose(tmp_path, probe)}"
        reset_to_running(probe, ev, tmp_path)

        # 5. a flood of unknown IDs for 2 s: counted and dropped, the daemon stays RUNNING. Natively at 10x the
        # nominal TorqueCell rate; in the TCG guest at 2x: each frame's decode costs the emulated CPU ~20x, and at
        # 10x (1000 frames/s at 100 Hz) a loaded host left the guest's daemon 11 ticks/s, its socket dropping
        # cell frames (CELL_IMPLAUSIBLE by sequence -- the right reaction to lost frames, but the CPU's speed
        # tested, not the function; seen in CI). The loop's own timing under a flood is bench/'s business.
        factor = 2.0 if IN_GUEST else 10.0
        gap_ms = max(0.1, 1000.0 / rig.rate_hz / factor)
        n_flood = int(2.0 * rig.rate_hz * factor)
        subprocess.run([need("cangen"), ch, "-g", f"{gap_ms:g}", "-I", "7A5", "-L", "8", "-n", str(n_flood)],
                       check=True, timeout=5 * ev)
        assert probe.ticks(50, ev), diagnose(tmp_path, probe)
        assert_running(probe, "after the flood of unknown IDs", tmp_path)

        # 6. SIGTERM: the last DynoCommand is safe
        rc, summary = finish(dmn, signal.SIGTERM, timeout=2 * ev)
        probe.quiet("DynoCommand", 1.0 if IN_GUEST else 0.3)
        assert rc == 0, diagnose(tmp_path, probe)
        last = probe.decoded("DynoCommand")[-1][1]
        assert last["DC_U"] == 0.0 and last["DC_Enable"] == 0
        finish(emu, signal.SIGTERM, timeout=2 * ev)
    finally:
        cell_watch.close()
        probe.close()
        dumper.send_signal(signal.SIGINT)
        dumper.wait(10)
    rx = summary["rx"]
    print(f"daemon rx counters: {rx}")
    assert rx["bad_crc"] >= 1, rx
    assert rx["repeated_counter"] >= n_replay - 1, rx
    assert rx["second_sender"] + rx["repeated_counter"] + rx["counter_jump"] >= 3, rx
    assert rx["unknown_id"] >= 0.9 * n_flood, rx
    # a pathology bound (timing is measured by demo and bench/): natively 1 % of the ticks; in the TCG guest,
    # whose vCPUs compete with everything else on the host, a busy host alone costs several per cent
    # natively a pathology bound (1 % of the ticks; timing is measured by demo and bench/); in the TCG guest the
    # overruns are the emulated CPU's speed (a CPU hog on the host: compute p50 5 ms of the 10 ms period), so
    # they are reported, not asserted
    print(f"overruns: {summary['overruns']} of {summary['ticks']} ticks")
    if not IN_GUEST:
        assert summary["overruns"] <= max(5, 0.01 * summary["ticks"]), summary
    from vvdyno_rt.telemetry.rundb import read_events, read_meta

    t0 = int(read_meta(tmp_path / "run.sqlite")["t0_monotonic_ns"]) * 1e-9
    bus_faults = [e[0] + t0 for e in read_events(tmp_path / "run.sqlite") if e[2] == "fault" and e[3].get("fault") == "BUS"]
    assert bus_faults, "no BUS fault event for the link going down"
    times["link_down_to_fault_s"] = min(t for t in bus_faults if t >= t_down_mono - 0.001) - t_down_mono
    for k, v in times.items():
        assert v is not None, (k, times)
    # the literal requirement: safe within 5 periods of the stale limit (+ the probe's view of the bus)
    assert times["sensor_stop_to_safe_s"] <= (rig.stale_ms / 1000.0) + 5 * rig.dt + 0.05 * slow, times

    # candump -L of the run decodes with cantools and our DBC, and the E2E of the real senders holds
    db = cantools.database.load_file(str(default_dbc_path()))
    ids = {m.frame_id: m for m in db.messages}
    checker = Codec(CanConfig(interface="socketcan", channel=ch, rate_check_factor=None))
    counts: dict[str, int] = {}
    decoded_u = []
    with can.LogReader(str(dump)) as reader:
        for m in reader:
            msg = ids.get(m.arbitration_id)
            if msg is None:
                continue
            vals = msg.decode(m.data, decode_choices=False)
            counts[msg.name] = counts.get(msg.name, 0) + 1
            if msg.name == "DynoCommand":
                decoded_u.append(vals["DC_U"])
            checker.check(m)
    assert counts.get("TorqueCell", 0) > 2 * rig.rate_hz and counts.get("DynoCommand", 0) > 2 * rig.rate_hz, counts
    assert all(-1.0 <= u <= 1.0 and math.isfinite(u) for u in decoded_u)
    dc = checker.checkers["DynoCommand"].stats
    assert dc.bad_crc == 0 and dc.accepted > 0.99 * counts["DynoCommand"], dc.as_dict()
    with capsys.disabled():
        print(f"\nvcan fault timing ({'guest' if IN_GUEST else 'native'}, {rig.rate_hz:g} Hz): "
              + ", ".join(f"{k}={v * 1000:.1f} ms" for k, v in times.items())
              + f"; candump frames {counts}; rx {rx}")
