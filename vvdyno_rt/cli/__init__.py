"""vvdyno-rt command line: one module per subcommand (the CLI grows by adding a file to COMMANDS)."""

from __future__ import annotations

import argparse
import importlib
import sys

class ShortErrorParser(argparse.ArgumentParser):
    """argparse's parser with a two-line error (the long usage of `run` is ~8 lines): the message, which
    names the option, and where to look. Exit 2 as argparse does. (Here, not in cli/common.py: that one pulls in
    the config models and numpy, 0.5 s a start, which `finalize` -- every unit stop's ExecStopPost -- needs none of.)"""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: {message}\n(see {self.prog} --help)\n")


COMMANDS = ["design", "sim", "run", "emulate", "demo", "monitor", "operate", "check", "replay", "verify", "identify",
            "commission", "report", "export", "finalize"]


def build_parser(only: str | None = None) -> tuple[argparse.ArgumentParser, dict]:
    """The parser; with ``only``, just that subcommand's module is imported (the others get a bare entry):
    each module pulls in its own stack (scipy, matplotlib, the verification procedures), ~0.5 s on a PC and
    10-20 s in the CI guest for a daemon start or an ExecStopPost that needs none of it."""
    from vvdyno_rt import __version__

    parser = ShortErrorParser(prog="vvdyno-rt", description="Virtual-vehicle controller for a hydrostatic dynamometer (DSCC2014-6290).")
    parser.add_argument("--version", action="version", version=f"vvdyno-rt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=ShortErrorParser)
    modules = {}
    for name in COMMANDS:
        if only is not None and name != only:
            sub.add_parser(name)
            continue
        try:
            mod = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"{__name__}.{name}":
                continue
            raise
        p = sub.add_parser(name, help=mod.HELP, description=mod.__doc__)
        mod.add_arguments(p)
        modules[name] = mod
    return parser, modules


# python-can imports asammdf (for MF4 logs) as soon as `can` is imported: ~0.5-1 s (it pulls in sympy and
# pandas), native threads and ~100 MB more for mlockall in every process; in the TCG guest 10-20 s of a start. Only export/report write MF4; everywhere else, and above all in the RT process, keep it out.
_NEED_ASAMMDF = {"export", "report"}


def _keep_asammdf_out(argv: list[str]) -> None:
    cmd = next((a for a in argv if not a.startswith("-")), None)
    if cmd not in _NEED_ASAMMDF and "asammdf" not in sys.modules:
        sys.modules["asammdf"] = None  # type: ignore[assignment]  # import fails fast -> python-can skips MF4


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # a process of its own (not main([...]) called by a program, whose modules are its own)
        _keep_asammdf_out(sys.argv[1:])  # before anything imports can
    from vvdyno_rt.errors import ConfigError, DesignError, InputError

    words = sys.argv[1:] if argv is None else argv
    cmd = next((a for a in words if not a.startswith("-")), None)
    parser, modules = build_parser(cmd if cmd in COMMANDS else None)
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    try:
        rc = int(modules[args.command].run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, inside the try, not at the interpreter's exit
        return rc
    except ConfigError as e:
        print(f"vvdyno-rt {args.command}: {e}", file=sys.stderr)
        return 2
    except DesignError as e:
        print(f"vvdyno-rt {args.command}: {e}", file=sys.stderr)
        return 2
    except InputError as e:
        print(f"vvdyno-rt {args.command}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # stdout closed early (`vvdyno-rt sim --json | head -c 10`): quiet, as a SIGPIPE'd tool would be.
        # Point stdout at devnull so the interpreter's final flush does not raise again (Python docs,
        # "Note on SIGPIPE"); 141 = 128 + SIGPIPE, what the shell shows for `yes | head`.
        _stdout_to_devnull()
        return 141


def _stdout_to_devnull() -> None:
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())
