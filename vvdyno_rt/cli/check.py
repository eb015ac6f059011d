"""Check a configuration before a run: config + DBC valid, the feedback design stable, the bus load from the
DBC cycle times and the bitrate (warning above can.busload_warn_fraction), and what real-time privileges this
machine would grant the daemon. Exit 0 when usable (warnings allowed), 2 when the config, DBC or design is bad."""

from __future__ import annotations

import sys

from ..bus.busload import bus_load_for_config
from ..bus.codec import Codec
from ..config import unsafe_settings
from ..control.from_config import design as design_of
from ..rt import rtsetup
from .common import add_config_options, load_controller, print_json
from .common_bus import add_bus_options, bus_overrides

HELP = "validate config + DBC, bus load, feedback stability and the RT privileges this machine grants"


def add_arguments(p) -> None:
    add_config_options(p)
    add_bus_options(p)
    p.add_argument("--no-rt-probe", action="store_true", help="skip probing SCHED_FIFO / mlockall / cpu_dma_latency")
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
    if cfg.can.control_auth and cfg.can.control_key_file is None:
        warnings.append("no can.control_key_file: every ControlRequest is refused (enable, reset), so the daemon can "
                        "run only with --autostart / supervisor.autostart (benches)")
    out["control"] = {"auth": cfg.can.control_auth, "key_file": str(cfg.can.control_key_file or ""),
                      "autostart": cfg.supervisor.autostart, "enable_timeout_ms": cfg.supervisor.enable_timeout_ms,
                      "reset_max_speed_rpm": cfg.supervisor.reset_max_speed_rpm}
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
    out["warnings"] = warnings
    if args.json:
        print_json(out)
    else:
        print(f"config ok; DBC {codec.dbc_path}")
        print(load.summary())
        print(f"feedback {des.structure}: discrete closed loop {'stable' if disc['stable'] else 'UNSTABLE'} "
              f"(max |z| {disc['max_pole_radius']:.6f}), PM {disc['phase_margin_deg']:.1f} deg")
        if "rt" in out:
            for k, v in (out["rt"].get("steps") or {}).items():
                if isinstance(v, dict):
                    print(f"  rt {k:16s} {v.get('status'):10s} {v.get('detail') or ''}")
        for w in warnings:
            print(f"WARNING: {w}")
    if not disc["stable"]:
        print("vvdyno-rt check: the feedback design is unstable (see `vvdyno-rt design`)", file=sys.stderr)
        return 2
    return 0
