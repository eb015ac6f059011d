"""Golden replay of a recorded raw CAN log (BLF/ASC from the daemon's --raw-log) through the controller.

With the config the run used (--from-run RUN.sqlite reads it from the run database), the replayed
DynoCommands must equal the recorded ones bit for bit (exit 0). With a changed config (--config/--set on
top) it reports how the commands would have differed: max and RMS ΔU and the first divergence (exit 1 when
they differ, so a golden test fails loudly). A truncated log (a BLF shorter than its header records or never
closed by its writer, an ASC without its "End TriggerBlock" line, or with --from-run fewer DynoCommands than
90 % of the run's ticks) is bad input: exit 2, "truncated", never a bit-exact pass on part of a run."""

from __future__ import annotations

import sqlite3
import sys


from vvdyno_rt.config import Config, ConfigError, load, stored_document
from vvdyno_rt.offline.replay import LogTruncated, read_log, replay
from vvdyno_rt.telemetry.rundb import read_events, read_meta
from vvdyno_rt.cli.common import add_config_options, print_json, print_table, split_sets

HELP = "replay a recorded raw CAN log through the controller; compare with the recorded DynoCommands"


def add_arguments(p) -> None:
    p.add_argument("log", metavar="LOG", help="raw CAN log (.blf / .asc) written by `vvdyno-rt run --raw-log`")
    p.add_argument("--from-run", metavar="RUN.sqlite", help="start from the config recorded in this run database")
    add_config_options(p)
    p.add_argument("--json", action="store_true")


TRUNCATED_SHARE = 0.9  # a log with fewer DynoCommands than this share of the run's ticks is cut short


def _db_ticks(path) -> int | None:
    import sqlite3

    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            return int(con.execute("SELECT COUNT(*) FROM samples").fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error:
        return None


def _tare_offset(db: str) -> float | None:
    """The cell zero the run tared before its first start (its "tare" event), None when it took none."""
    try:
        for _t, _lv, ev, detail in read_events(db):
            if ev == "tare":
                return float(detail["offset_nm"])
    except (sqlite3.Error, KeyError, TypeError, ValueError):
        return None
    return None


def run(args) -> int:
    base = {}
    if args.from_run:
        try:
            raw = read_meta(args.from_run)["config_yaml"]
        except Exception as e:  # noqa: BLE001 - not a run database, or one without a recorded config
            raise ConfigError(f"{args.from_run}: cannot read the recorded config ({type(e).__name__}: {e})") from None
        base = stored_document(raw, f"{args.from_run}: meta config_yaml")  # as strict as a config file
    ctl_sets, plant_sets = split_sets(args.sets)
    if plant_sets:
        raise ConfigError(f"--set plant.{plant_sets[0]}: replay has no plant")
    cfg = load(Config, args.config, ctl_sets, base=base, check_codec=True)
    tare = _tare_offset(args.from_run) if args.from_run and cfg.supervisor.tare else None
    res = replay(cfg, read_log(args.log), tare_offset_nm=tare).as_dict()
    res["tare_offset_nm"] = tare
    res["log"] = args.log
    if args.from_run:
        n_db = _db_ticks(args.from_run)
        res["run_ticks"] = n_db
        if n_db and res["ticks"] < TRUNCATED_SHARE * n_db:
            # a log cut short in a format with no end mark: it holds fewer ticks than the run recorded
            raise LogTruncated(f"{args.log}: truncated: {res['ticks']} DynoCommands, but the run database "
                               f"{args.from_run} recorded {n_db} ticks")
    if args.json:
        print_json(res)
    else:
        print(f"replay of {args.log}: {res['compared']} DynoCommands compared ({res['running_ticks']} RUNNING)")
        print_table(res, ["bit_exact", "payload_exact", "mismatches", "max_abs_du", "rms_du", "first_divergence_s",
                          "first_divergence_tick", "rx_frames", "rx_rejected"])
    if res["compared"] == 0:
        print(f"vvdyno-rt replay: {args.log}: no DynoCommand found in the log (is it the daemon's --raw-log?)", file=sys.stderr)
        return 2
    return 0 if res["bit_exact"] else 1
