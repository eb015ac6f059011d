"""Check a configuration before a run: config + DBC valid, the feedback design stable, the bus load from the
DBC cycle times and the bitrate (warning above can.busload_warn_fraction), the controller's plant model against
the rig's physical parameters (warning above controller.feedback.model_check_fraction), and what real-time privileges this
machine would grant the daemon. With --interface (or a config whose can.interface names a real bus) it opens that
bus, listens --listen seconds (receive-only) and reports each message the daemon expects: its rate against the
DBC's cycle time and its E2E status. Exit 0 when usable (warnings allowed), 1 when the bus cannot be opened or an
expected message is missing or fails its E2E checks, 2 when the config, DBC or design is bad."""

from __future__ import annotations

import sys

from vvdyno_rt.bus.busload import bus_load_for_config
from vvdyno_rt.bus.codec import Codec
from vvdyno_rt.config import unsafe_settings
from vvdyno_rt.control.from_config import design as design_of
from vvdyno_rt.procedures.identify import model_vs_rig, model_vs_rig_warning
from vvdyno_rt.runtime.supervisor import drive_stale_limit_ms
from vvdyno_rt.runtime import rtsetup
from vvdyno_rt.cli.common import add_config_options, load_controller, positive_float, print_json
from vvdyno_rt.cli.common_bus import add_bus_options, bus_overrides

HELP = "validate config + DBC, bus load, feedback stability and the RT privileges this machine grants"


def add_arguments(p) -> None:
    add_config_options(p)
    add_bus_options(p)
    p.add_argument("--no-rt-probe", action="store_true", help="skip probing SCHED_FIFO / mlockall / cpu_dma_latency")
    p.add_argument("--listen", type=positive_float, default=2.0, metavar="S",
                   help="seconds to listen on the bus for the expected messages (default 2)")
    p.add_argument("--json", action="store_true")


def run(args) -> int:
    args.sets = list(args.sets) + bus_overrides(args)
    cfg = load_controller(args, codec=True)  # a bad DBC / signal map / E2E exemption: ConfigError, exit 2
    codec = Codec(cfg.can)
    load = bus_load_for_config(cfg.can)
    des = design_of(cfg)
    disc = des.checks["discrete"]
    out = {
        "config": "ok",
        "dbc": str(codec.dbc_path),
        "messages": {m.name: hex(m.frame_id) for m in codec.db.messages},
        "bus_load": load.as_dict(),
        "design": {"structure": des.structure, "stable": disc["stable"], "max_pole_radius": disc["max_pole_radius"],
                   "phase_margin_deg": disc["phase_margin_deg"], "gain_margin_db": disc["gain_margin_db"]},
        "loop": {"rate_hz": cfg.loop.rate_hz, "trigger": cfg.loop.trigger},
    }
    # every protection knowingly weakened (supervisor.unsafe_acknowledge) and autostart
    warnings = [f"unsafe setting: {s}" for s in unsafe_settings(cfg)]
    # the controller's model against the rig's physics (non-fatal: a mismatch costs fidelity, not safety)
    mvr = model_vs_rig(cfg)
    out["model_vs_rig"] = mvr
    if (w := model_vs_rig_warning(mvr)) is not None:
        warnings.append(w)
    if cfg.can.control_auth and cfg.can.control_key_file is None:
        warnings.append("no can.control_key_file: every ControlRequest is refused (enable, reset), so the daemon can "
                        "run only with --autostart / supervisor.autostart (benches)")
    out["control"] = {"auth": cfg.can.control_auth, "key_file": str(cfg.can.control_key_file or ""),
                      "autostart": cfg.supervisor.autostart, "enable_timeout_ms": cfg.supervisor.enable_timeout_ms,
                      "reset_max_speed_rpm": cfg.supervisor.reset_max_speed_rpm}
    out["staleness"] = staleness(cfg, codec, warnings)
    out["protection"] = protection(codec, warnings)
    if load.warning:
        warnings.append(f"bus load {100 * load.total_worst:.1f} % worst case is above {100 * load.warn_fraction:.0f} %: "
                        "use 1 Mbit/s or CAN FD, or fewer 1 ms frames")
    if not args.no_rt_probe:
        lp = cfg.loop
        pr = rtsetup.probe(priority=lp.rt_priority, cpus=lp.cpu_affinity, lock_memory=lp.lock_memory,
                           dma_latency=lp.cpu_dma_latency)
        out["rt"] = pr
        refused = [k for k, v in (pr.get("steps") or {}).items() if isinstance(v, dict) and v.get("status") == "refused"]
        if refused:
            warnings.append(f"RT privileges refused: {', '.join(refused)} (the loop still runs, with more jitter)")
    failures: list[str] = []
    if getattr(args, "interface", None) or cfg.can.interface != "virtual":
        out["bus"] = listen_to_bus(cfg, codec, args.listen, warnings, failures)
    else:
        out["bus"] = {"checked": False, "why": "can.interface is 'virtual' (in-process): give --interface/--channel to "
                                              "open the cell's bus"}
    out["warnings"] = warnings
    out["failures"] = failures
    if args.json:
        print_json(out)
    else:
        print(f"config ok; DBC {codec.dbc_path}")
        print(load.summary())
        sl = out["staleness"]
        print(f"staleness: torque cell {sl['cell']['stale_ms']:g} ms (DBC cycle "
              + ", ".join(f"{n} {c} ms" for n, c in sl["cell"]["cycle_ms"].items())
              + f"); drive status {sl['drive']['limit_ms']:g} ms ({'derived from ' if sl['drive']['derived'] else 'set; '}"
              f"DBC cycle {sl['drive']['cycle_ms']} ms)")
        pt = out["protection"]
        print("E2E: " + ", ".join(f"{n} {'on' if on else 'OFF'}" for n, on in pt["e2e"].items())
              + f"; status bits checked: cell {', '.join(pt['status_bits']['cell']) or 'none'}; drive "
              + ", ".join(pt["status_bits"]["drive"]))
        print(f"feedback {des.structure}: discrete closed loop {'stable' if disc['stable'] else 'UNSTABLE'} "
              f"(max |z| {disc['max_pole_radius']:.6f}), PM {disc['phase_margin_deg']:.1f} deg")
        pm = mvr["params"]
        print(f"model vs rig: frequency responses differ by up to {100 * mvr['freq_response_max_rel_error']:.1f} % "
              f"(limit {100 * mvr['tolerance_fraction']:.0f} %); "
              + ", ".join(f"{k} {v['model']:.4g}/{v['rig']:.4g}" for k, v in pm.items()))
        if "rt" in out:
            if out["rt"].get("error"):
                print(f"  rt probe failed: {out['rt']['error']}")
            for k, v in (out["rt"].get("steps") or {}).items():
                if isinstance(v, dict):
                    print(f"  rt {k:16s} {v.get('status'):10s} {v.get('detail') or ''}")
        b = out["bus"]
        if not b["checked"]:
            print(f"bus: not checked: {b['why']}")
        elif b.get("opened"):
            print(f"bus {b['bus']}: listened {b['listen_s']:g} s, {b['frames']} frames")
            for name, m in b["messages"].items():
                rate = f"{m['rate_hz']:.0f} Hz" if m["rate_hz"] is not None else "-"
                exp = f"{m['expected_hz']:.0f} Hz" if m["expected_hz"] else "event"
                e2e = "ok" if m["e2e_errors"] == 0 else ", ".join(f"{k} {n}" for k, n in m["e2e"].items() if n)
                print(f"  {name:16s} {m['id']}  {'expected' if m['expected'] else 'seen':8s} {rate:>8s} (DBC {exp}) "
                      f"{m['rate_status']:8s} E2E {e2e}")
        for w in warnings:
            print(f"WARNING: {w}")
        for f in failures:
            print(f"FAIL: {f}")
    if not disc["stable"]:
        print("vvdyno-rt check: the feedback design is unstable (see `vvdyno-rt design`)", file=sys.stderr)
        return 2
    return 1 if failures else 0


def staleness(cfg, codec: Codec, warnings: list[str]) -> dict:
    """The cell's and the drive's staleness limits against their DBC cycle times (docs/supervisor.md#faults): a
    limit under two cycles trips on one late frame; a message with no cycle time cannot be judged."""
    sv = cfg.supervisor
    cell_cycles = {m.name: m.cycle_time for m in codec.cell_messages}
    for name, cyc in cell_cycles.items():
        if not cyc:
            warnings.append(f"torque-cell message {name} has no cycle time in its DBC (GenMsgCycleTime): "
                            f"supervisor.stale_ms ({sv.stale_ms:g} ms) cannot be checked against it")
        elif sv.stale_ms < 2 * cyc:
            warnings.append(f"supervisor.stale_ms {sv.stale_ms:g} ms is below two cycles of {name} ({cyc} ms): "
                            "one late frame is STALE_SENSOR")
    ds_cycle, ds_name = codec.drive_status_message.cycle_time, codec.drive_status_message.name
    limit = drive_stale_limit_ms(sv, ds_cycle)
    if not ds_cycle:
        warnings.append(f"{ds_name} has no cycle time in its DBC (GenMsgCycleTime): the drive limit is {limit:g} ms "
                        "(an assumed 100 ms cycle); set supervisor.drive_stale_ms")
    elif limit < 2 * ds_cycle:
        warnings.append(f"supervisor.drive_stale_ms {limit:g} ms is below two cycles of {ds_name} ({ds_cycle} ms): "
                        "one late status is DRIVE_STALE")
    return {"cell": {"stale_ms": sv.stale_ms, "cycle_ms": cell_cycles},
            "drive": {"limit_ms": limit, "cycle_ms": ds_cycle, "derived": sv.drive_stale_ms is None}}


def protection(codec: Codec, warnings: list[str]) -> dict:
    """What protects each measurement the supervisor relies on: E2E (CRC and counter) per received cell / drive
    message, and the status bits the supervisor acts on. A message without E2E is a warning: a repeated, frozen or
    corrupted frame of it is then taken as new."""
    out: dict = {"e2e": {}, "status_bits": {}}
    for m in (*codec.cell_messages, codec.drive_status_message):
        chk = codec.checkers[m.name]
        out["e2e"][m.name] = chk.data_ids is not None
        if chk.data_ids is None:
            warnings.append(f"{m.name} ({hex(m.frame_id)}) is received without E2E (no CRC, no counter): a repeated, "
                            "frozen or corrupted frame is taken as new; only staleness and plausibility protect it")
    bits = codec.status_bits()
    out["status_bits"] = bits
    if not bits["cell"]:
        warnings.append("the torque cell reports no status bits the supervisor checks (no TC_Status, no "
                        "can.signals.status.bits): its own fault / invalid bits are not seen (only staleness, steps "
                        "and ranges)")
    if not any("emergency stop" in b for b in bits["drive"]):
        warnings.append(f"the drive's status ({codec.drive_status_message.name}) maps no bit to 'emergency stop' "
                        "(can.drive.status.bits): a pressed E-stop is not seen by the software")
    return out


def listen_to_bus(cfg, codec: Codec, listen_s: float, warnings: list[str], failures: list[str]) -> dict:
    """Open the configured bus receive-only, listen, and judge what the daemon needs: the torque-cell message(s)
    and DynoStatus at their DBC rates with clean E2E; another controller's DynoCommand is a warning."""
    import time

    from vvdyno_rt.bus.factory import BusOpenError, open_bus
    from vvdyno_rt.runtime.monitor import ListenOnlyBus, Monitor

    label = f"{cfg.can.interface}:{cfg.can.channel}"
    try:
        bus = ListenOnlyBus(open_bus(cfg.can.model_copy(update={"kernel_filters": False})))
    except BusOpenError as e:
        failures.append(f"bus {label}: {e}")
        return {"checked": True, "opened": False, "bus": label, "error": str(e)}
    mon = Monitor(codec, window_s=listen_s)
    t0 = time.monotonic()
    try:
        mon.t0 = t0
        mon.first_t = t0  # rates over the whole listening time, also when the first frame comes late
        while (left := t0 + listen_s - time.monotonic()) > 0:
            try:
                m = bus.recv(min(left, 0.1))
            except Exception as e:  # noqa: BLE001 - the bus went down while we listened
                failures.append(f"bus {label}: receive failed: {type(e).__name__}: {e}")
                break
            if m is not None:
                mon.feed(m, time.monotonic())
    finally:
        bus.shutdown()
    snap = mon.snapshot(time.monotonic(), history=False)
    expected = {rx.name for rx in codec.checkers.values() if rx.kind == "cell"} | {codec.drive_status_message.name}
    msgs = {}
    for name, m in snap["messages"].items():
        m = dict(m, expected=name in expected)
        if name in expected or m["frames"]:
            msgs[name] = m
        if name in expected:
            if m["rate_status"] == "missing":
                failures.append(f"{name} ({m['id']}): no frame in {listen_s:g} s on {label}")
            elif m["e2e_errors"]:
                failures.append(f"{name} ({m['id']}): {m['e2e_errors']} frames fail E2E "
                                f"({', '.join(f'{k} {n}' for k, n in m['e2e'].items() if n)})")
            elif m["rate_status"] in ("low", "high"):
                warnings.append(f"{name} ({m['id']}): {m['rate_hz']:.0f} Hz, the DBC says {m['expected_hz']:.0f} Hz")
    if msgs.get(codec.drive_command_message.name, {}).get("frames"):
        warnings.append("DynoCommand is on the bus: another controller is running (a daemon started now would "
                        "fault SECOND_CONTROLLER)")
    if snap["unknown_frames"]:
        warnings.append(f"{snap['unknown_frames']} frames with IDs not in the DBC")
    return {"checked": True, "opened": True, "bus": label, "listen_s": listen_s, "frames": snap["frames"],
            "messages": msgs, "unknown_frames": snap["unknown_frames"], "error_frames": snap["error_frames"]}
