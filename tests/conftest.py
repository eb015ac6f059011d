"""Shared pytest setup for vvdyno-rt tests.

The vcan harness (tests/harness/vcan_guest.py) gives tests marked ``@pytest.mark.vcan`` a real SocketCAN
``vcan0``: on the host when its kernel has vcan, else inside a QEMU guest booted once per session, else
they are skipped with the reason. ``python -m tests.harness.vcan_guest status`` says which and why.
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

_TESTS = str(Path(__file__).resolve().parent)
if _TESTS not in sys.path:  # also works with --import-mode=importlib
    sys.path.insert(0, _TESTS)

from harness.vcan_guest import VcanGuestPlugin  # noqa: E402


def _compile_the_package() -> None:
    """Bytecode for vvdyno_rt/ before the tests start their processes. With PYTHONDONTWRITEBYTECODE set (these
    machines set it) no process writes any, so every daemon, emulator and CLI a test starts compiled the package
    from source again: 0.4 s a start here, seconds in the QEMU guest (which reads this tree over 9p). compileall
    writes regardless of the variable, only what is missing or stale; the guest uses what the host wrote."""
    import compileall

    from harness.vcan_guest import in_guest

    if not in_guest():
        compileall.compile_dir(str(Path(_TESTS).parent / "vvdyno_rt"), quiet=1, workers=1)


def pytest_configure(config: pytest.Config) -> None:
    _compile_the_package()
    if not config.pluginmanager.has_plugin("vvdyno-vcan-guest"):
        config.pluginmanager.register(VcanGuestPlugin(config), "vvdyno-vcan-guest")
    if not config.pluginmanager.has_plugin("vvdyno-systemd-guest"):
        # tests marked systemd: the shipped units under systemd 252 booted as PID 1 in a QEMU guest
        config.pluginmanager.register(VcanGuestPlugin(config, kind="systemd"), "vvdyno-systemd-guest")


@pytest.fixture
def vcan_channel(request: pytest.FixtureRequest) -> str:
    """SocketCAN channel for tests marked ``vcan`` (up natively, or inside the QEMU guest)."""
    if request.node.get_closest_marker("vcan") is None:
        pytest.fail("the vcan_channel fixture is only for tests marked @pytest.mark.vcan")
    return "vcan0"


@pytest.fixture
def control_key(tmp_path: Path) -> tuple[Path, bytes]:
    """(a root-only key file, its AES-128 key) for authenticated ControlRequests: pass the file as
    ``can.control_key_file`` to the daemon / Codec, send with ``ControlClient(codec, key).request(...)``."""
    from vvdyno_rt.bus.config import write_control_key

    path = tmp_path / "control.key"
    return path, write_control_key(path)
