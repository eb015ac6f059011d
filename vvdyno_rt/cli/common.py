"""Options and loading shared by the subcommands."""

from __future__ import annotations

import argparse
import json
import sys

from ..config import Config, ConfigError, PlantConfig, load_config, load_plant
from ..metrics import json_safe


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
        print(f"  {k:<{width}}  {v}", file=out)


def new_db_ok(path, command: str) -> bool:
    """False (and the reason on stderr) when `path` is an existing run database: one run per file."""
    from ..rundb import RunDBExists, check_new

    try:
        check_new(path)
    except RunDBExists as e:
        print(f"vvdyno-rt {command}: --db: {e}", file=sys.stderr)
        return False
    return True
