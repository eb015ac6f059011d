"""Options and loading shared by the subcommands."""

from __future__ import annotations

from vvdyno_rt import errors as _errors

import argparse
import json
import math
import os
import sys

from vvdyno_rt.config import Config, ConfigError, PlantConfig, load_config, load_plant
from vvdyno_rt.reports.metrics import json_safe


def add_config_options(p: argparse.ArgumentParser, plant: bool = False) -> None:
    p.add_argument("--config", "-c", action="append", default=[], metavar="YAML",
                   help="controller config file; repeat to layer (later wins)")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="sets",
                   help="override one field, e.g. controller.feedback.omega_n_rad_s=20 (plant.* goes to the plant config)")
    if plant:
        p.add_argument("--plant", action="append", default=[], metavar="YAML",
                       help="plant (emulator truth) config file; repeat to layer")


def split_sets(sets: list[str]) -> tuple[list[str], list[str]]:
    ctl, pl = [], []
    for s in sets:
        (pl if s.startswith("plant.") else ctl).append(s[len("plant."):] if s.startswith("plant.") else s)
    return ctl, pl


def load_both(args: argparse.Namespace, codec: bool = False) -> tuple[Config, PlantConfig]:
    """The controller and the plant config; ``codec``: also check the CAN catalogue (commands that use the bus)."""
    ctl_sets, plant_sets = split_sets(args.sets)
    cfg = load_config(args.config, ctl_sets, check_codec=codec)
    pc = load_plant(getattr(args, "plant", []) or [], plant_sets, set_prefix="plant.")
    return cfg, pc


def load_controller(args: argparse.Namespace, codec: bool = False) -> Config:
    ctl_sets, plant_sets = split_sets(args.sets)
    if plant_sets:
        raise ConfigError(f"--set plant.{plant_sets[0]}: this command has no plant config")
    return load_config(args.config, ctl_sets, check_codec=codec)


def print_json(obj) -> None:
    sys.stdout.write(json.dumps(json_safe(obj), sort_keys=True) + "\n")
    sys.stdout.flush()


def print_table(d: dict, keys: list[str] | None = None, out=None) -> None:
    out = out or sys.stdout
    keys = keys or list(d)
    width = max(len(k) for k in keys) if keys else 0
    for k in keys:
        v = d.get(k)
        if isinstance(v, float):
            v = f"{v:.4g}"
        elif isinstance(v, dict):
            v = ", ".join(f"{kk} {vv:.4g}" if isinstance(vv, float) else f"{kk} {vv}" for kk, vv in v.items())
        print(f"  {k:<{width}}  {v}", file=out)


def new_db_ok(path, command: str) -> bool:
    """False (and the reason on stderr) when `path` is an existing run database: one run per file."""
    from pathlib import Path

    from vvdyno_rt.telemetry.rundb import RunDBExists, check_new

    if Path(str(path)).is_dir():
        raise InputError(f"--db {path}: is a directory; expected a file path")
    try:
        check_new(path)
    except RunDBExists as e:
        print(f"vvdyno-rt {command}: --db: {e}", file=sys.stderr)
        return False
    return True


# --------------------------------------------------------------------------------------------------
# Command-line values and paths: every bad one exits 2 with a message naming the option, before anything
# (a bus, a logger, a database) is opened.
# --------------------------------------------------------------------------------------------------
InputError = _errors.InputError  # defined in vvdyno_rt/errors.py (the CLI catches it from there)


def _number(text: str, kind=float) -> float:
    try:
        x = kind(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got {text!r}") from None
    if kind is float and not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return x


def _checked(name: str, kind, ok, expect: str):
    def conv(text: str):
        x = _number(text, kind)
        if not ok(x):
            raise argparse.ArgumentTypeError(f"expected {expect}, got {text!r}")
        return x

    conv.__name__ = name
    return conv


finite_float = _checked("finite_float", float, lambda x: True, "a finite number")
positive_float = _checked("positive_float", float, lambda x: x > 0, "a finite number > 0")
nonneg_float = _checked("nonneg_float", float, lambda x: x >= 0, "a finite number >= 0")
positive_int = _checked("positive_int", int, lambda x: x >= 1, "an integer >= 1")
nonneg_int = _checked("nonneg_int", int, lambda x: x >= 0, "an integer >= 0")
seed_int = _checked("seed_int", int, lambda x: 0 <= x <= 2**63 - 1, "an integer in [0, 2^63-1]")
unit_fraction = _checked("unit_fraction", float, lambda x: 0 < x <= 1, "a number in (0, 1]")
rt_priority = _checked("rt_priority", int, lambda x: 0 <= x <= 99, "a SCHED_FIFO priority 0..99 (0 = none)")

# the daemon writes ~200 bytes per tick to its run database (0.2 MB/s at 1 kHz)
RUNDB_BYTES_PER_TICK = 200
RUNDB_FLOOR_BYTES = 50_000_000  # refused below this when no --duration says how much the run needs
RUNDB_MARGIN_BYTES = 10_000_000


def rundb_need_bytes(rate_hz: float, duration_s: float | None) -> int:
    """Free space a run database needs: what --duration would write (plus a margin), else a floor."""
    if duration_s is None:
        return RUNDB_FLOOR_BYTES
    return int(duration_s * rate_hz * RUNDB_BYTES_PER_TICK) + RUNDB_MARGIN_BYTES


def check_writable_path(path, option: str, kind: str = "file", need_bytes: int | None = None) -> None:
    """Raise InputError("<option> <path>: <why>") unless `path` can be written as a `kind` ("file" or "dir"):
    not a directory when a file is expected (nor a file when a directory is), its directory exists or can be
    created, is writable (a real probe: os.access says yes to root everywhere, also in /proc) and not on a
    read-only filesystem; with need_bytes, that much free space there. Creates the missing directories."""
    import os
    import tempfile
    from pathlib import Path

    text = str(path)

    def bad(why: str):
        raise InputError(f"{option} {text}: {why}")

    if not text.strip():
        bad("empty path")
    if "\0" in text:
        bad("the path contains a NUL byte")
    p = Path(text).absolute()
    try:
        if kind == "file":
            if p.is_dir():
                bad("is a directory; expected a file path")
            if p.exists() and not p.is_file():
                bad("exists and is not a regular file")
            d = p.parent
        else:
            if p.exists() and not p.is_dir():
                bad("exists and is not a directory; expected a directory")
            d = p
        anc = d
        while not anc.exists() and anc != anc.parent:
            anc = anc.parent
        if not anc.is_dir():
            bad(f"{anc} is not a directory")
        st = os.statvfs(anc)
        if st.f_flag & os.ST_RDONLY:
            bad(f"{anc} is on a read-only filesystem")
        if not d.exists():
            try:
                d.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                bad(f"cannot create the directory {d} ({e.strerror or e})")
        try:
            fd, probe = tempfile.mkstemp(prefix=".vvdyno-write-probe-", dir=d)
        except OSError as e:
            bad(f"cannot write in the directory {d} ({e.strerror or e})")
        os.close(fd)
        os.unlink(probe)
        if kind == "file" and p.exists() and not os.access(p, os.W_OK):
            bad("the file is not writable")
        if need_bytes is not None:
            st = os.statvfs(d)
            free = st.f_bavail * st.f_frsize
            if free < need_bytes:
                bad(f"{free / 1e6:.0f} MB free on {d}, the run needs ~{need_bytes / 1e6:.0f} MB "
                    f"({RUNDB_BYTES_PER_TICK} B per tick; shorten --duration or free space)")
    except OSError as e:  # a name too long, a loop of symlinks, ...
        bad(f"{e.strerror or e}")


def check_design(cfg: Config) -> None:
    """The controller design as the daemon computes it (DesignError -> exit 2), before anything is opened."""
    from vvdyno_rt.control.core import Controller

    Controller.from_config(cfg)


def check_run_paths(args, db_path: str | None, rate_hz: float) -> None:
    """`run`'s output paths: --db-dir, the run database (with the free space --duration needs), --raw-log."""
    if getattr(args, "db_dir", None):
        check_writable_path(args.db_dir, "--db-dir", kind="dir")
    if db_path:
        opt = "--db" if args.db else ("--db-dir" if args.db_dir else "--db (default)")
        check_writable_path(db_path, opt, need_bytes=rundb_need_bytes(rate_hz, args.duration))
    if getattr(args, "raw_log", None):
        check_new_raw_log(args.raw_log)


def check_new_raw_log(path) -> None:
    """--raw-log: a suffix one of python-can's writers takes (.blf, .asc, ...; the logger process would otherwise log
    the failure and run on without a raw log), a path that can be written, and a new file (never overwritten)."""
    from pathlib import Path

    from can.io.logger import MESSAGE_WRITERS

    suffixes = [x.lower() for x in Path(str(path)).suffixes]
    if suffixes and suffixes[-1] in (".gz",) and len(suffixes) > 1:
        suffixes = suffixes[:-1]  # python-can compresses .xxx.gz
    if not suffixes or suffixes[-1] not in MESSAGE_WRITERS:
        raise InputError(f"--raw-log {path}: expected a file name ending in one of {', '.join(sorted(MESSAGE_WRITERS))} "
                         "(python-can's log writers; .blf or .asc for replay)")
    check_writable_path(path, "--raw-log")
    if os.path.exists(path):
        raise InputError(f"--raw-log {path}: the file exists; give a new path (a raw CAN log is never appended to or "
                         "overwritten)")


def check_readable_file(path, what: str) -> None:
    """An input file: exists, is a regular file, can be read (InputError naming it otherwise)."""
    import os
    from pathlib import Path

    p = Path(str(path))
    if not p.exists():
        raise InputError(f"{what} {path}: no such file")
    if p.is_dir():
        raise InputError(f"{what} {path}: is a directory; expected a file")
    if not os.access(p, os.R_OK):
        raise InputError(f"{what} {path}: not readable")
