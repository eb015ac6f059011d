"""A procedure over a bus starts the plant emulator: `verify` and `identify` refuse (exit 2, before any process
starts) every bus that could reach hardware, so an emulated torque cell and drive never join a real rig's bus."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from vvdyno_rt.cli import main
from vvdyno_rt.cli.common_bus import ARPHRD_CAN, emulator_bus_refusal


def _netdev(root: Path, name: str, device_dir: str, link_type: int) -> None:
    """A /sys/class/net/<name> entry as the kernel makes it: a symlink into /sys/devices/<...>/net/<name>."""
    real = root / "devices" / device_dir / "net" / name
    real.mkdir(parents=True)
    (real / "type").write_text(f"{link_type}\n")
    cls = root / "class" / "net"
    cls.mkdir(parents=True, exist_ok=True)
    os.symlink(real, cls / name)


@pytest.fixture
def sysfs(tmp_path):
    _netdev(tmp_path, "vcan0", "virtual", ARPHRD_CAN)
    _netdev(tmp_path, "vxcan1", "virtual", ARPHRD_CAN)
    _netdev(tmp_path, "can0", "pci0000:00/0000:00:1c.0/0000:03:00.0", ARPHRD_CAN)  # a PCIe CAN card
    _netdev(tmp_path, "vcan9", "pci0000:00/0000:00:14.0/usb1/1-2/1-2:1.0", ARPHRD_CAN)  # a USB adapter renamed vcan9
    _netdev(tmp_path, "dummy0", "virtual", 1)  # a virtual Ethernet-type device
    return str(tmp_path / "class" / "net")


def test_only_buses_that_cannot_reach_hardware_are_accepted(sysfs):
    assert emulator_bus_refusal("socketcan", "vcan0", sysfs) is None
    assert emulator_bus_refusal("socketcan", "vxcan1", sysfs) is None
    assert emulator_bus_refusal("virtual", "anything", sysfs) is None
    assert emulator_bus_refusal("remote", None, sysfs) is None
    why = emulator_bus_refusal("socketcan", "can0", sysfs)
    assert "not a virtual bus" in why and "hardware device" in why and "emulated torque cell and drive" in why
    assert "hardware device" in emulator_bus_refusal("socketcan", "vcan9", sysfs)  # the name does not decide
    assert "not a CAN device" in emulator_bus_refusal("socketcan", "dummy0", sysfs)
    assert "no such network device" in emulator_bus_refusal("socketcan", "can7", sysfs)
    for iface in ("pcan", "kvaser", "vector", "slcan", "gs_usb", "udp_multicast"):
        why = emulator_bus_refusal(iface, "ch", sysfs)
        assert why is not None and f"--interface {iface}" in why, iface


@pytest.fixture
def no_process(monkeypatch):
    """Starting a vvdyno-rt process (the emulator, the daemon) fails the test: the refusal comes before them.
    Other processes (a library probing ldconfig at import) go through."""
    real = subprocess.Popen

    def guarded(args, *a, **k):  # noqa: ANN001, ANN002, ANN003
        if "vvdyno" in str(args):
            raise AssertionError(f"a process was started: {args}")
        return real(args, *a, **k)

    monkeypatch.setattr(subprocess, "Popen", guarded)


@pytest.mark.parametrize("argv", [
    ["identify", "--interface", "socketcan", "--channel", "can0"],
    ["identify", "--interface", "pcan", "--channel", "PCAN_USBBUS1"],
    ["verify", "inertia", "--interface", "socketcan", "--channel", "can0"],
    ["verify", "response", "--interface", "kvaser", "--channel", "0"],
])
def test_a_procedure_on_a_real_bus_exits_2_before_any_process(argv, no_process, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "not a virtual bus" in err or "no such network device" in err, err
    assert f"--interface {argv[argv.index('--interface') + 1]}" in err
    assert not list(tmp_path.iterdir())  # no run database, no truth file, nothing written


def test_the_guard_sees_a_procedure_that_does_start_its_processes(no_process, tmp_path, monkeypatch):
    """The control: on an accepted bus (the loopback hub) the same command gets as far as starting the emulator."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(AssertionError, match="a process was started"):
        main(["verify", "response", "--interface", "remote", "--no-db"])


def _ip(*argv: str) -> None:
    subprocess.run(["ip", "link", *argv], check=True, capture_output=True, timeout=30)


@pytest.mark.vcan
def test_on_a_hardware_can_card_the_procedures_exit_2_whatever_its_name(vcan_channel, no_process, capsys, tmp_path,
                                                                         monkeypatch):
    """The real kernel's view, not a fake sysfs: in the vcan guest QEMU emulates a Kvaser PCIcan card (SJA1000,
    the kvaser_pci driver), can0 -- a CAN device that is hardware to the kernel. identify and verify on it: exit 2
    before any process, naming the device; renamed vcan5 it is refused the same; the guest's vcan0 is accepted."""
    from harness.vcan_guest import in_guest

    card = Path("/sys/class/net/can0")
    if not card.exists():
        if in_guest():
            pytest.fail("the vcan guest has no can0: the emulated kvaser_pci card did not come up (console log)")
        pytest.skip("no hardware CAN device on this machine (the QEMU guest has an emulated one)")
    assert int((card / "type").read_text()) == ARPHRD_CAN and "/devices/virtual/" not in os.path.realpath(card)
    assert emulator_bus_refusal("socketcan", vcan_channel) is None  # the control: the guest's vcan0 is accepted
    monkeypatch.chdir(tmp_path)
    name = "can0"
    try:
        for rename_to in (None, "vcan5"):
            if rename_to:
                _ip("set", name, "down")
                _ip("set", name, "name", rename_to)
                name = rename_to
            for argv in (["identify", "--interface", "socketcan", "--channel", name],
                         ["verify", "inertia", "--interface", "socketcan", "--channel", name]):
                assert main(argv) == 2, argv
                err = capsys.readouterr().err
                assert "not a virtual bus" in err and "hardware device" in err and f"--channel {name}" in err, err
        assert not list(tmp_path.iterdir())  # nothing written
    finally:
        if name != "can0":
            _ip("set", name, "name", "can0")
