"""Golden replay of a recorded raw CAN log (BLF/ASC from the daemon's --raw-log) through the controller.

With the config the run used (--from-run RUN.sqlite reads it from the run database), the replayed
DynoCommands must equal the recorded ones bit for bit (exit 0). With a changed config (--config/--set on
top) it reports how the commands would have differed: max and RMS ΔU and the first divergence (exit 1 when
they differ, so a golden test fails loudly)."""

from __future__ import annotations

import yaml

from ..config import Config, ConfigError, load
from ..replay import read_log, replay
from ..rundb import read_meta
from .common import add_config_options, print_json, print_table, split_sets

HELP = "replay a recorded raw CAN log through the controller; compare with the recorded DynoCommands"


def add_arguments(p) -> None:
    p.add_argument("log", metavar="LOG", help="raw CAN log (.blf / .asc) written by `vvdyno-rt run --raw-log`")
    p.add_argument("--from-run", metavar="RUN.sqlite", help="start from the config recorded in this run database")
    add_config_options(p)
    p.add_argument("--json", action="store_true")


def run(args) -> int:
    base = {}
    if args.from_run:
        try:
            base = yaml.safe_load(read_meta(args.from_run)["config_yaml"]) or {}
        except Exception as e:  # noqa: BLE001
            raise ConfigError(f"{args.from_run}: cannot read the recorded config ({type(e).__name__}: {e})") from None
    ctl_sets, plant_sets = split_sets(args.sets)
    if plant_sets:
        raise ConfigError(f"--set plant.{plant_sets[0]}: replay has no plant")
    cfg = load(Config, args.config, ctl_sets, base=base, check_codec=True)
    res = replay(cfg, read_log(args.log)).as_dict()
    res["log"] = args.log
    if args.json:
        print_json(res)
    else:
        print(f"replay of {args.log}: {res['compared']} DynoCommands compared ({res['running_ticks']} RUNNING)")
        print_table(res, ["bit_exact", "payload_exact", "mismatches", "max_abs_du", "rms_du", "first_divergence_s",
                          "first_divergence_tick", "rx_frames", "rx_rejected"])
    if res["compared"] == 0:
        print("replay: no DynoCommand found in the log (is it the daemon's --raw-log?)")
        return 2
    return 0 if res["bit_exact"] else 1
