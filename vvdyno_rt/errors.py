"""The errors the command line turns into exit status 2 (bad input), in one dependency-free module: the CLI
catches them without importing the config, the control design or the bus stacks they come from."""

from __future__ import annotations


class ConfigError(Exception):
    """Invalid configuration. str() is the full, human-readable message."""


class DesignError(Exception):
    """The design is unusable (unstable discrete loop, ...)."""


class InputError(Exception):
    """A bad command-line value or path; main prints "vvdyno-rt <cmd>: <message>" and exits 2."""
