"""Real SocketCAN ``vcan0`` for tests marked ``@pytest.mark.vcan``, natively or in a QEMU guest.

Modes, decided lazily (only when a vcan test is about to run):

native  the host kernel has CAN and ``vcan0`` is up (or root can create it): tests run on the host.
guest   otherwise, when ``qemu-system-x86_64``, a static busybox and an unpacked Debian kernel are
        available (``tests/harness/install-guest-deps.sh``): ONE QEMU guest per session (``-accel tcg``)
        boots that kernel with a tiny initramfs, mounts the host root over 9p, creates vcan0 and runs
        exactly the selected vcan tests with the host's interpreter (``sys.executable``) in the host's
        rootdir. Each guest report is sent back (pytest's own report serialization) and logged on the
        host as that item's result, so passes/failures/skips count as real tests.
skip    neither: vcan tests are skipped with the reason.

Tests marked ``systemd`` go the same way to a second guest that boots systemd 252 as PID 1 on an overlay of
the host root (VVDYNO_SYSTEMD_MODE auto|guest|native|skip; native = install the units on THIS machine).

Environment knobs:
  VVDYNO_VCAN_MODE          auto (default) | native | guest | skip
  VVDYNO_REQUIRE_GUEST_TESTS  1: a vcan/systemd test that would skip fails instead (.ci/run sets it)
  VVDYNO_GUEST_CACHE        cache dir (default /var/cache/vvdyno-rt/guest): kernel/<ver>/ (from the
                            install script), initramfs/, jobs/ (per-run dir with console.log)
  VVDYNO_GUEST_KERNEL       kernel version to use (default: newest unpacked)
  VVDYNO_GUEST_SMP / _MEM   vCPUs (2) / MiB (2048)
  VVDYNO_GUEST_TIMEOUT      seconds for the whole guest run (720); VVDYNO_GUEST_BOOT_TIMEOUT (300)
  VVDYNO_GUEST_9P_CACHE     9p cache mode for the host root: loose (default) | none | mmap
  VVDYNO_GUEST_ENV          extra comma-separated env var names to pass into the guest
  VVDYNO_GUEST_CPU          qemu -cpu model (max)
  VVDYNO_GUEST_KERNEL_ARGS  appended to the kernel command line (e.g. "loglevel=7" to debug a boot)
  VVDYNO_GUEST_OVERLAP      0 (default): each guest when its first item comes, the host waiting; 1: a pytest
                            session boots its first guest as soon as it starts and the next when that one is done,
                            runs the host's tests meanwhile and reports the guests' items last (slower here: the
                            host's SCHED_FIFO processes starve qemu)
  VVDYNO_GUEST_HWCAN        1 (default): the vcan guest has an emulated PCI CAN card too (can0, kvaser_pci)
  VVDYNO_GUEST_NICE         nice value of qemu (0)
Inside the guest: VVDYNO_IN_GUEST=1 (no recursion; tests may use it to relax timing: Python there is
~15-25x slower), VVDYNO_GUEST_RESULT, VVDYNO_GUEST_NODEIDS. The guest sees the host's files at the
same paths, except /proc /sys /dev /run and /tmp: /tmp is a guest-private tmpfs (or, when the checkout,
interpreter or cache live under /tmp, the host's /tmp with TMPDIR=/run/tmp). The 9p mount caches
(cache=loose): do not edit the host files a guest run is using. The guest's pytest is started with
PYTEST_DISABLE_PLUGIN_AUTOLOAD=1 plus ``-p <module>`` for each plugin the host loaded (autoload would
assertion-rewrite whole plugin distributions, ~30 s in the guest); VVDYNO_GUEST_AUTOLOAD=1 turns that off.

CLI (from the repo root):  python -m tests.harness.vcan_guest status | build | run -- <pytest args>
                           | exec -- <command>
"""
from __future__ import annotations

import dataclasses
import gzip
import hashlib
import inspect
import io
import json
import lzma
import os
import re
import shlex
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable

import pytest

HERE = Path(__file__).resolve().parent
GUEST_INIT = HERE / "guest_init.sh"
INITRAMFS_FORMAT = 3  # bump when the initramfs layout changes

MARK = "vcan"
SYSTEMD_MARK = "systemd"  # tests of the shipped units under systemd 252 booted as PID 1 in the guest
ENV_IN_GUEST = "VVDYNO_IN_GUEST"
ENV_KIND = "VVDYNO_GUEST_KIND"  # inside a guest: "vcan" (busybox init, vcan0 up) or "systemd" (systemd PID 1)
ENV_RESULT = "VVDYNO_GUEST_RESULT"
ENV_NODEIDS = "VVDYNO_GUEST_NODEIDS"
DEFAULT_CACHE = "/var/cache/vvdyno-rt/guest"
INSTALL_HINT = "run tests/harness/install-guest-deps.sh (as root)"

# Load order is computed from each module's .modinfo "depends="; these are the roots.
REQUIRED_MODULES = ["virtio_pci", "9pnet_virtio", "9p", "can", "can_raw", "vcan"]
# overlay: systemd mode; kvaser_pci (sja1000, can-dev): the driver of the emulated PCI CAN card (HWCAN_ARGS)
OPTIONAL_MODULES = ["can_bcm", "can_gw", "can_isotp", "vxcan", "virtio_rng", "overlay", "kvaser_pci"]
# The vcan guest also has a CAN controller that is hardware to its kernel: QEMU's emulated Kvaser PCIcan
# (SJA1000) on a bus of its own, nothing attached to the host -- can0 under /sys/devices/pci..., where a procedure
# that would start the emulator must refuse it (tests/test_procedure_buses.py). VVDYNO_GUEST_HWCAN=0: without it.
HWCAN_ARGS = ["-object", "can-bus,id=canbus0", "-device", "kvaser_pci,canbus=canbus0"]

MARK_INIT_DONE = "vvdyno-guest: init done"
MARK_STAGE2 = "vvdyno-guest: stage2 start"
MARK_DONE = "vvdyno-guest: command done rc="

PASS_ENV = ["PATH", "HOME", "USER", "LOGNAME", "LANG", "LC_ALL", "LC_CTYPE", "TZ", "PYTHONPATH",
            "PYTHONHASHSEED", "PYTHONWARNINGS", "PYTHONDONTWRITEBYTECODE", "PYTHONPYCACHEPREFIX",
            "VIRTUAL_ENV", "PYENV_ROOT", "PYENV_VERSION", "CI"]
HARNESS_ENV = {"VVDYNO_VCAN_MODE", "VVDYNO_SYSTEMD_MODE", "VVDYNO_REQUIRE_GUEST_TESTS", ENV_IN_GUEST, ENV_RESULT, ENV_NODEIDS, ENV_KIND}


def _env_int(name: str, default: int) -> int:
    try:
        return int(os.environ.get(name, "") or default)
    except ValueError:
        return default


def in_guest() -> bool:
    return os.environ.get(ENV_IN_GUEST) == "1"


def guest_kind() -> str | None:
    return (os.environ.get(ENV_KIND) or "vcan") if in_guest() else None


def systemd_is_pid1() -> bool:
    """Is this machine booted with systemd as PID 1 (sd_booted(): /run/systemd/system exists)?"""
    return os.path.isdir("/run/systemd/system")


# ----------------------------------------------------------------------------------------------
# Probing and the decision
# ----------------------------------------------------------------------------------------------

@dataclasses.dataclass
class NativeProbe:
    ok: bool        # vcan0 exists and is up (possibly just created)
    why: str        # why not (or how)


@dataclasses.dataclass
class KernelInfo:
    version: str
    root: Path      # dpkg -x tree
    vmlinuz: Path
    moddir: Path


@dataclasses.dataclass
class GuestProbe:
    qemu: str | None
    kernel: KernelInfo | None
    busybox: str | None
    missing: list[str]


@dataclasses.dataclass
class Decision:
    mode: str       # "native" | "guest" | "skip"
    reason: str


def decide(native: NativeProbe, guest: GuestProbe | None, forced: str = "auto") -> Decision:
    """Pure decision: which mode the vcan tests run in, and why. ``guest`` may be None when it was
    not probed (native already works)."""
    forced = (forced or "auto").strip().lower()
    if forced == "skip":
        return Decision("skip", "vcan tests disabled by VVDYNO_VCAN_MODE=skip")
    if forced == "native":
        return Decision("native", "forced by VVDYNO_VCAN_MODE=native" + ("" if native.ok else f" ({native.why})"))
    if forced not in ("auto", "guest"):
        return Decision("skip", f"bad VVDYNO_VCAN_MODE={forced!r} (auto|native|guest|skip)")
    if forced == "auto" and native.ok:
        return Decision("native", native.why)
    if guest is not None and not guest.missing:
        kv = guest.kernel.version if guest.kernel else "?"
        why = "forced by VVDYNO_VCAN_MODE=guest" if forced == "guest" else f"no native vcan ({native.why})"
        return Decision("guest", f"{why}; QEMU guest with Debian kernel {kv}")
    missing = ", ".join(guest.missing) if guest is not None else "guest not probed"
    head = f"no vcan: {native.why}" if forced == "auto" else "VVDYNO_VCAN_MODE=guest"
    return Decision("skip", f"{head} and {missing}; {INSTALL_HINT}")


def _iface_up(name: str) -> bool | None:
    """None: no such interface; else whether it is an up CAN interface."""
    base = Path("/sys/class/net") / name
    try:
        flags = int((base / "flags").read_text().strip(), 16)
        iftype = int((base / "type").read_text().strip())
    except (OSError, ValueError):
        return None
    return bool(flags & 0x1) and iftype == 280  # IFF_UP, ARPHRD_CAN


def probe_native(create: bool = True, channel: str = "vcan0") -> NativeProbe:
    """Is there a usable ``vcan0`` on this kernel? With ``create``, try to make one (root only)."""
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.close()
    except (OSError, AttributeError) as e:
        return NativeProbe(False, f"kernel lacks CAN (AF_CAN socket: {e})")
    up = _iface_up(channel)
    if up:
        return NativeProbe(True, f"{channel} is up on the host kernel")
    ip = shutil.which("ip") or next((p for p in ("/usr/sbin/ip", "/sbin/ip") if os.path.exists(p)), None)
    if os.geteuid() != 0 or ip is None:
        what = "down" if up is False else "missing"
        how = "not root" if ip else "no ip(8)"
        return NativeProbe(False, f"{channel} {what} and cannot create it ({how}; "
                                  f"sudo ip link add dev {channel} type vcan && sudo ip link set up {channel})")
    if not create:
        return NativeProbe(True, f"kernel has CAN; would create {channel} with ip link (root)")
    cmds = ([[ip, "link", "add", "dev", channel, "type", "vcan"]] if up is None else []) + \
           [[ip, "link", "set", "up", channel]]
    for cmd in cmds:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
        if r.returncode != 0:
            return NativeProbe(False, f"`{' '.join(cmd[1:])}` failed: {r.stderr.strip() or r.returncode}")
    if _iface_up(channel):
        return NativeProbe(True, f"created {channel} on the host kernel")
    return NativeProbe(False, f"{channel} created but not up")


def cache_dir() -> Path:
    return Path(os.environ.get("VVDYNO_GUEST_CACHE") or DEFAULT_CACHE)


def work_dir() -> Path:
    """Writable dir for initramfs/ and jobs/: the cache dir, or a per-user one when it is read-only."""
    c = cache_dir()
    try:
        c.mkdir(parents=True, exist_ok=True)
        if os.access(c, os.W_OK):
            return c
    except OSError:
        pass
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "vvdyno-rt" / "guest"


def _version_key(v: str) -> list:
    return [int(x) if x.isdigit() else x for x in re.split(r"(\d+)", v)]


def find_kernel(cache: Path | None = None) -> tuple[KernelInfo | None, str]:
    kroot = (cache or cache_dir()) / "kernel"
    want = os.environ.get("VVDYNO_GUEST_KERNEL")
    try:
        vers = sorted((d.name for d in kroot.iterdir() if (d / ".complete").exists()), key=_version_key)
    except OSError:
        vers = []
    if want:
        vers = [v for v in vers if v == want]
    if not vers:
        return None, f"no unpacked Debian kernel{' ' + want if want else ''} in {kroot}"
    v = vers[-1]
    d = kroot / v
    k = KernelInfo(v, d, d / "boot" / f"vmlinuz-{v}", d / "lib" / "modules" / v)
    if not k.vmlinuz.is_file() or not k.moddir.is_dir():
        return None, f"kernel {v} in {d} is incomplete"
    return k, ""


def is_static_elf(path: str | Path) -> bool:
    try:
        with open(path, "rb") as f:
            h = f.read(64)
            if h[:4] != b"\x7fELF" or h[4] != 2:
                return False
            phoff, = struct.unpack_from("<Q", h, 0x20)
            phentsize, phnum = struct.unpack_from("<HH", h, 0x36)
            f.seek(phoff)
            ph = f.read(phentsize * phnum)
    except OSError:
        return False
    return all(struct.unpack_from("<I", ph, i * phentsize)[0] != 3 for i in range(phnum))  # PT_INTERP


def find_busybox() -> str | None:
    for p in [shutil.which("busybox"), "/bin/busybox", "/usr/bin/busybox"]:
        if p and os.path.exists(p) and is_static_elf(p):
            return os.path.realpath(p)
    return None


def probe_guest() -> GuestProbe:
    missing = []
    qemu = shutil.which(os.environ.get("VVDYNO_GUEST_QEMU") or "qemu-system-x86_64")
    if not qemu:
        missing.append("qemu-system-x86_64 not installed")
    kernel, why = find_kernel()
    if kernel is None:
        missing.append(why)
    busybox = find_busybox()
    if not busybox:
        missing.append("no static busybox (busybox-static)")
    return GuestProbe(qemu, kernel, busybox, missing)


def resolve(create: bool = True) -> tuple[Decision, NativeProbe, GuestProbe | None]:
    forced = os.environ.get("VVDYNO_VCAN_MODE", "auto")
    if in_guest():
        return Decision("native", "inside the QEMU guest"), NativeProbe(True, "in guest"), None
    if forced.lower() in ("auto", "native"):
        native = probe_native(create=create)
    else:
        native = NativeProbe(False, "not probed")
    guest = None if (native.ok and forced.lower() == "auto") else probe_guest()
    return decide(native, guest, forced), native, guest


def resolve_systemd() -> Decision:
    """Where the ``systemd`` tests run: in the systemd guest (default), natively only when asked
    (VVDYNO_SYSTEMD_MODE=native on a machine booted with systemd: the tests install and start the units
    on THIS machine), else skipped with the reason."""
    forced = (os.environ.get("VVDYNO_SYSTEMD_MODE") or "auto").strip().lower()
    if in_guest():
        return Decision("native", "inside the systemd QEMU guest")
    if forced == "skip":
        return Decision("skip", "systemd tests disabled by VVDYNO_SYSTEMD_MODE=skip")
    if forced == "native":
        if systemd_is_pid1():
            return Decision("native", "VVDYNO_SYSTEMD_MODE=native: the units are installed on this machine")
        return Decision("skip", "VVDYNO_SYSTEMD_MODE=native but this machine was not booted with systemd")
    if forced not in ("auto", "guest"):
        return Decision("skip", f"bad VVDYNO_SYSTEMD_MODE={forced!r} (auto|guest|native|skip)")
    g = probe_guest()
    missing = list(g.missing)
    if not os.path.exists("/lib/systemd/systemd"):
        missing.append("no /lib/systemd/systemd (apt-get install systemd)")
    if g.kernel is not None and not any((g.kernel.moddir / "kernel" / "fs" / "overlayfs").glob("overlay.ko*")):
        missing.append(f"kernel {g.kernel.version} has no overlay module")
    if missing:
        return Decision("skip", "no systemd guest: " + "; ".join(missing) + f"; {INSTALL_HINT}")
    return Decision("guest", f"systemd 252 as PID 1 in a QEMU guest with Debian kernel {g.kernel.version}")


# ----------------------------------------------------------------------------------------------
# Initramfs
# ----------------------------------------------------------------------------------------------

def elf_modinfo(data: bytes) -> dict[str, str]:
    """key=value pairs of a kernel module's .modinfo section."""
    if data[:4] != b"\x7fELF" or data[4] != 2:
        raise ValueError("not an ELF64 object")
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)

    def sh(i: int) -> tuple[int, int, int]:
        base = shoff + i * shentsize
        name, = struct.unpack_from("<I", data, base)
        off, size = struct.unpack_from("<QQ", data, base + 0x18)
        return name, off, size

    _, stroff, _ = sh(shstrndx)
    out: dict[str, str] = {}
    for i in range(shnum):
        name, off, size = sh(i)
        nm = data[stroff + name: data.index(b"\0", stroff + name)]
        if nm == b".modinfo":
            for kv in data[off:off + size].split(b"\0"):
                if b"=" in kv:
                    k, v = kv.decode(errors="replace").split("=", 1)
                    out.setdefault(k, v)
    return out


def read_module(path: Path) -> bytes:
    raw = path.read_bytes()
    name = path.name
    if name.endswith(".ko"):
        return raw
    if name.endswith(".ko.xz"):
        return lzma.decompress(raw)
    if name.endswith(".ko.gz"):
        return gzip.decompress(raw)
    if name.endswith(".ko.zst"):
        zstd = shutil.which("zstd")
        if not zstd:
            raise RuntimeError(f"{path} is zstd-compressed and zstd is not installed")
        return subprocess.run([zstd, "-dc", str(path)], capture_output=True, check=True).stdout
    raise ValueError(f"not a kernel module: {path}")


def _modname(filename: str) -> str:
    return re.sub(r"\.ko(\.(xz|gz|zst))?$", "", filename).replace("-", "_")


def module_closure(moddir: Path, roots: Iterable[str],
                   optional: Iterable[str] = ()) -> list[tuple[str, Path, bytes]]:
    """(name, path, uncompressed bytes) for roots + optional + their dependencies, dependencies first.
    Builtin modules (modules.builtin) are left out."""
    index: dict[str, Path] = {}
    for dirpath, _, files in os.walk(moddir / "kernel"):
        for f in files:
            if re.search(r"\.ko(\.(xz|gz|zst))?$", f):
                index.setdefault(_modname(f), Path(dirpath) / f)
    builtin = set()
    try:
        lines = (moddir / "modules.builtin").read_text().splitlines()
        builtin = {_modname(Path(ln.strip()).name) for ln in lines if ln.strip()}
    except OSError:
        pass
    order: list[tuple[str, Path, bytes]] = []
    state: dict[str, int] = {}

    def visit(name: str, required: bool) -> None:
        name = name.replace("-", "_")
        if state.get(name) == 2 or name in builtin:
            return
        if state.get(name) == 1:
            raise RuntimeError(f"module dependency cycle at {name}")
        p = index.get(name)
        if p is None:
            if required:
                raise RuntimeError(f"kernel module {name} not found under {moddir}")
            return
        data = read_module(p)
        state[name] = 1
        for dep in filter(None, elf_modinfo(data).get("depends", "").split(",")):
            visit(dep, True)
        state[name] = 2
        order.append((name, p, data))

    for r in roots:
        visit(r, True)
    for o in optional:
        visit(o, False)
    return order


def cpio_newc(entries: Iterable[tuple[str, int, bytes | None, tuple[int, int]]]) -> bytes:
    """A newc cpio archive. entries: (path, st_mode, data, (rdev major, minor)). data may be a
    symlink target for S_IFLNK."""
    out = io.BytesIO()
    ino = 1

    def rec(name: str, mode: int, data: bytes, rdev: tuple[int, int], nlink: int) -> None:
        nonlocal ino
        nb = name.encode() + b"\0"
        hdr = "070701" + "".join(f"{x:08X}" for x in (
            ino, mode, 0, 0, nlink, 0, len(data), 0, 0, rdev[0], rdev[1], len(nb), 0))
        out.write(hdr.encode() + nb)
        out.write(b"\0" * (-(110 + len(nb)) % 4))
        out.write(data)
        out.write(b"\0" * (-len(data) % 4))
        ino += 1

    for name, mode, data, rdev in entries:
        rec(name.lstrip("/"), mode, data or b"", rdev, 2 if (mode & 0o170000) == 0o040000 else 1)
    rec("TRAILER!!!", 0, b"", (0, 0), 1)
    return out.getvalue()


def build_initramfs(kernel: KernelInfo, busybox: str, outdir: Path | None = None,
                    log: Callable[[str], None] = lambda s: None) -> Path:
    """Build (or reuse) <work>/initramfs/<kver>-<key>.cpio.gz; keyed by everything that goes in."""
    outdir = outdir or work_dir() / "initramfs"
    init = GUEST_INIT.read_bytes()
    bb = Path(busybox).read_bytes()
    key = hashlib.sha256()
    for part in (str(INITRAMFS_FORMAT).encode(), kernel.version.encode(), init, bb,
                 ",".join(REQUIRED_MODULES + OPTIONAL_MODULES).encode(),
                 (kernel.root / ".complete").read_bytes()):
        key.update(hashlib.sha256(part).digest())
    out = outdir / f"{kernel.version}-{key.hexdigest()[:16]}.cpio.gz"
    if out.exists():
        return out
    t0 = time.monotonic()
    mods = module_closure(kernel.moddir, REQUIRED_MODULES, OPTIONAL_MODULES)
    d, f, c = 0o040755, 0o100755, 0o020000
    entries: list[tuple[str, int, bytes | None, tuple[int, int]]] = [
        (p, d, None, (0, 0)) for p in ("bin", "dev", "proc", "sys", "mnt", "tmp", "lib", "lib/modules")]
    entries += [("dev/console", c | 0o600, None, (5, 1)), ("dev/null", c | 0o666, None, (1, 3)),
                ("bin/busybox", f, bb, (0, 0)), ("init", f, init, (0, 0)),
                ("bin/sh", 0o120777, b"busybox", (0, 0)),
                ("modules.list", 0o100644, "".join(f"{n}.ko\n" for n, _, _ in mods).encode(), (0, 0))]
    entries += [(f"lib/modules/{n}.ko", 0o100644, data, (0, 0)) for n, _, data in mods]
    blob = gzip.compress(cpio_newc(entries), compresslevel=6, mtime=0)
    outdir.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".tmp{os.getpid()}")
    tmp.write_bytes(blob)
    os.replace(tmp, out)
    for old in outdir.glob(f"{kernel.version}-*.cpio.gz"):
        if old != out:
            old.unlink(missing_ok=True)
    log(f"built initramfs {out} ({len(blob) // 1024} KiB, {len(mods)} modules: "
        f"{' '.join(n for n, _, _ in mods)}) in {time.monotonic() - t0:.1f} s")
    return out


# ----------------------------------------------------------------------------------------------
# Booting and running
# ----------------------------------------------------------------------------------------------

@dataclasses.dataclass
class GuestRun:
    job: Path
    console_log: Path
    result_path: Path
    argv: list[str]
    qemu_argv: list[str] = dataclasses.field(default_factory=list)
    t_start: float = 0.0
    t_stage2: float | None = None
    t_done: float | None = None
    t_exit: float | None = None
    rc: int | None = None            # guest command's exit status
    qemu_rc: int | None = None
    error: str | None = None         # harness-level failure (boot timeout, crash, ...)
    smp: int = 0
    mem: int = 0
    guest_timeout: float = 0.0
    kernel: str = ""
    _proc: subprocess.Popen | None = None
    _threads: list[threading.Thread] = dataclasses.field(default_factory=list)
    _finished: threading.Event = dataclasses.field(default_factory=threading.Event)

    @property
    def boot_s(self) -> float | None:
        return None if self.t_stage2 is None else self.t_stage2 - self.t_start

    @property
    def run_s(self) -> float | None:
        if self.t_stage2 is None:
            return None
        end = self.t_done or self.t_exit
        return None if end is None else end - self.t_stage2

    @property
    def finished(self) -> bool:
        return self._finished.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._finished.wait(timeout)

    def kill(self, why: str | None = None) -> None:
        p = self._proc
        if p is not None and p.poll() is None:
            if why and not self.error:
                self.error = why
            p.kill()


def _guest_env(extra: dict[str, str]) -> dict[str, str]:
    names = list(PASS_ENV) + [n.strip() for n in os.environ.get("VVDYNO_GUEST_ENV", "").split(",") if n.strip()]
    names += [n for n in os.environ if n.startswith("VVDYNO_") and n not in HARNESS_ENV
              and not n.startswith("VVDYNO_GUEST_")]
    env = {n: os.environ[n] for n in names if n in os.environ}
    env.setdefault("PATH", "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin")
    env.setdefault("HOME", "/root")
    env.update({"TMPDIR": "/tmp", "TERM": "dumb", "COLUMNS": "120", "PYTHONUNBUFFERED": "1", ENV_IN_GUEST: "1"})
    env.update(extra)
    return env


def _stage2_script(run: GuestRun, cwd: str, env: dict[str, str], kind: str = "vcan") -> str:
    q = shlex.quote
    vcan = ["if [ ! -e /sys/class/net/vcan0 ]; then ip link add dev vcan0 type vcan; fi",
            "ip link set up vcan0"] if kind == "vcan" else []  # systemd: the units under test bring it up
    lines = [
        "#!/bin/sh",
        "# written by tests/harness/vcan_guest.py; run by the guest as PID 1 after switch_root",
        "# (systemd mode: by vvdyno-guest-run.service under systemd as PID 1)",
        f'echo "{MARK_STAGE2}, uptime $(cut -d" " -f1 /proc/uptime) s"',
        *(f"export {k}={q(v)}" for k, v in sorted(env.items())),
        *vcan,
        "ip -brief link 2>/dev/null || ip link",
        f"cd {q(cwd)} || echo 'vvdyno-guest: cannot cd to {cwd}'",
        # the guest also bounds itself (rc 124), so a qemu orphaned by a killed host still powers off
        f"if command -v timeout >/dev/null; then T='timeout -k 10 {int(run.guest_timeout)}'; else T=; fi",
        "$T " + " ".join(q(a) for a in run.argv),
        "rc=$?",
        f"echo $rc > {q(str(run.job / 'rc'))}",
        f'echo "{MARK_DONE}$rc, uptime $(cut -d" " -f1 /proc/uptime) s"',
        "sync",
        "echo o > /proc/sysrq-trigger",
        "sleep 20 2>/dev/null",
        "",
    ]
    return "\n".join(lines)


def _systemd_units(job: Path) -> dict[str, str]:
    """The runner units of the systemd guest: a target with nothing but basic.target and one service
    that runs stage2.sh (the tests), its output on the console the host reads."""
    return {
        "vvdyno-guest.target": "\n".join([
            "[Unit]", "Description=vvdyno-rt test harness guest", "Requires=basic.target",
            "After=basic.target", "Wants=vvdyno-guest-run.service", "AllowIsolate=yes", ""]),
        "vvdyno-guest-run.service": "\n".join([
            "[Unit]", "Description=vvdyno-rt test harness: the test run", "After=basic.target systemd-journald.service",
            "[Service]", "Type=oneshot", f"ExecStart=/bin/sh {job}/stage2.sh", "StandardOutput=journal+console",
            "StandardError=journal+console", "TimeoutStartSec=infinity", ""]),
    }


def _die_with_parent() -> None:
    """preexec_fn: SIGKILL qemu when the process that started it dies (PR_SET_PDEATHSIG); qemu's nice value
    VVDYNO_GUEST_NICE (0)."""
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, 9, 0, 0, 0)
    except Exception:  # noqa: BLE001 - best effort
        pass
    try:
        os.nice(_env_int("VVDYNO_GUEST_NICE", 0))
    except OSError:
        pass


def host_tmp_needed(*paths: str | Path) -> bool:
    """Does the guest need the host's /tmp (checkout, interpreter or job dir under it)?"""
    for p in paths:
        for q in {os.path.abspath(p), os.path.realpath(p)}:
            if q == "/tmp" or q.startswith("/tmp/"):
                return True
    return False


def _prune_jobs(jobs: Path, keep: int = 8, min_age_s: float = 3600) -> None:
    """Keep the newest ``keep`` job dirs, and any younger than ``min_age_s`` (may still be running)."""
    try:
        old = sorted((d for d in jobs.iterdir() if d.is_dir()), key=lambda d: d.stat().st_mtime)
    except OSError:
        return
    now = time.time()
    for d in old[:-keep] if len(old) > keep else []:
        try:
            if now - max(d.stat().st_mtime, (d / "console.log").stat().st_mtime) > min_age_s:
                shutil.rmtree(d, ignore_errors=True)
        except OSError:
            shutil.rmtree(d, ignore_errors=True)


def start_guest(argv: list[str], cwd: str, extra_env: dict[str, str] | None = None,
                tee: Callable[[str], None] | None = None, log: Callable[[str], None] = lambda s: None,
                timeout: float | None = None, boot_timeout: float | None = None,
                nodeids: list[str] | None = None, kind: str = "vcan") -> GuestRun:
    """Boot the guest in the background and run ``argv`` (cwd ``cwd``) inside it. Returns at once;
    use ``GuestRun.wait()``. With ``nodeids``, the guest's pytest keeps only those items (the guest
    plugin filters on VVDYNO_GUEST_NODEIDS). kind "vcan": busybox init, vcan0 up; "systemd": systemd
    as PID 1 on an overlay of the host root. Raises RuntimeError when prerequisites are missing."""
    probe = probe_guest()
    if probe.missing:
        raise RuntimeError("cannot boot the vcan guest: " + "; ".join(probe.missing) + f"; {INSTALL_HINT}")
    assert probe.kernel and probe.busybox and probe.qemu
    initrd = build_initramfs(probe.kernel, probe.busybox, log=log)
    jobs = work_dir() / "jobs"
    jobs.mkdir(parents=True, exist_ok=True)
    _prune_jobs(jobs)
    job = Path(tempfile.mkdtemp(prefix=time.strftime(f"%Y%m%d-%H%M%S-{os.getpid()}-"), dir=jobs))
    job.chmod(0o755)
    if re.search(r"[\s\"']", str(job)):
        raise RuntimeError(f"cache path {job} must not contain spaces or quotes (kernel command line)")
    run = GuestRun(job=job, console_log=job / "console.log", result_path=job / "result.jsonl", argv=list(argv))
    run.smp = _env_int("VVDYNO_GUEST_SMP", 2)
    run.mem = _env_int("VVDYNO_GUEST_MEM", 2048)
    run.kernel = probe.kernel.version
    timeout = timeout or _env_int("VVDYNO_GUEST_TIMEOUT", 720)
    boot_timeout = boot_timeout or _env_int("VVDYNO_GUEST_BOOT_TIMEOUT", 300)
    run.guest_timeout = timeout + 60  # backstop only (orphaned qemu); the host kills qemu at `timeout`
    p9cache = os.environ.get("VVDYNO_GUEST_9P_CACHE", "loose")
    tmpmode = "host" if host_tmp_needed(cwd, job, run.argv[0]) else "tmpfs"
    extra = {ENV_RESULT: str(run.result_path), ENV_KIND: kind, **(extra_env or {})}
    if nodeids is not None:
        (job / "nodeids.txt").write_text("".join(n + "\n" for n in nodeids))
        extra[ENV_NODEIDS] = str(job / "nodeids.txt")
    env = _guest_env(extra)
    if tmpmode == "host" and kind != "systemd":  # systemd: /tmp is on the overlay (writes stay in the guest)
        env["TMPDIR"] = "/run/tmp"  # guest-private tmpfs; /tmp is the host's (see guest_init.sh)
    (job / "stage2.sh").write_text(_stage2_script(run, cwd, env, kind))
    if kind == "systemd":
        unitdir = job / "root" / "etc" / "systemd" / "system"
        unitdir.mkdir(parents=True)
        for name, text in _systemd_units(job).items():
            (unitdir / name).write_text(text)
        # Debian's tmp.conf says "D /tmp": systemd-tmpfiles --boot would empty /tmp (in the overlay only, but a
        # checkout or interpreter under /tmp would vanish for the tests); keep /tmp as the host has it
        (job / "root" / "etc" / "tmpfiles.d").mkdir(parents=True)
        (job / "root" / "etc" / "tmpfiles.d" / "tmp.conf").write_text("d /tmp 1777 root root -\n")
    secmodel = "passthrough" if os.geteuid() == 0 else "none"
    cmdline = (f"console=ttyS0 panic=-1 quiet mitigations=off vvdyno_job={job} vvdyno_9pcache={p9cache} "
               f"vvdyno_tmp={tmpmode} vvdyno_mode={'systemd' if kind == 'systemd' else 'plain'} "
               + ("systemd.show_status=0 " if kind == "systemd" else "")
               + os.environ.get('VVDYNO_GUEST_KERNEL_ARGS', '')).strip()
    run.qemu_argv = [
        probe.qemu, "-accel", "tcg", "-cpu", os.environ.get("VVDYNO_GUEST_CPU", "max"),
        "-smp", str(run.smp), "-m", str(run.mem),
        "-nodefaults", "-no-user-config", "-display", "none", "-serial", "stdio", "-nic", "none",
        "-no-reboot", "-kernel", str(probe.kernel.vmlinuz), "-initrd", str(initrd), "-append", cmdline,
        "-fsdev", f"local,id=hostroot,path=/,security_model={secmodel},multidevs=remap",
        "-device", "virtio-9p-pci,fsdev=hostroot,mount_tag=host0",
        "-device", "virtio-rng-pci",
    ] + (HWCAN_ARGS if kind == "vcan" and os.environ.get("VVDYNO_GUEST_HWCAN", "1") != "0" else [])
    (job / "qemu.cmd").write_text(" ".join(shlex.quote(a) for a in run.qemu_argv) + "\n")
    run.t_start = time.monotonic()
    run._proc = subprocess.Popen(run.qemu_argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=_die_with_parent)

    def reader() -> None:
        assert run._proc and run._proc.stdout
        with open(run.console_log, "wb") as logf:
            for raw in iter(run._proc.stdout.readline, b""):
                line = raw.decode(errors="replace").rstrip("\r\n")
                logf.write(f"[{time.monotonic() - run.t_start:7.2f}] {line}\n".encode())
                logf.flush()
                if run.t_stage2 is None and MARK_STAGE2 in line:
                    run.t_stage2 = time.monotonic()
                elif MARK_DONE in line and run.t_done is None:
                    run.t_done = time.monotonic()
                if tee:
                    tee(line)

    def watchdog() -> None:
        p = run._proc
        assert p
        while p.poll() is None:
            now = time.monotonic() - run.t_start
            if run.t_stage2 is None and now > boot_timeout:
                run.kill(f"vcan guest did not boot within {boot_timeout} s")
            elif now > timeout:
                run.kill(f"vcan guest run exceeded {timeout} s (VVDYNO_GUEST_TIMEOUT); qemu killed")
            time.sleep(0.2)
        rthread.join(10)
        run.t_exit = time.monotonic()
        run.qemu_rc = p.returncode
        try:
            run.rc = int((job / "rc").read_text().strip())
        except (OSError, ValueError):
            if not run.error:
                run.error = (f"vcan guest exited (qemu rc {p.returncode}) before the command finished"
                             if run.t_stage2 else f"vcan guest failed to boot (qemu rc {p.returncode})")
        run._finished.set()

    rthread = threading.Thread(target=reader, name="vcan-guest-console", daemon=True)
    wthread = threading.Thread(target=watchdog, name="vcan-guest-watchdog", daemon=True)
    run._threads = [rthread, wthread]
    rthread.start()
    wthread.start()
    return run


class ResultTail:
    """Incrementally read the guest's JSON-lines result file."""

    def __init__(self, path: Path):
        self.path = path
        self.pos = 0
        self.buf = b""

    def poll(self) -> list[dict]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.pos)
                chunk = f.read()
        except FileNotFoundError:
            return []
        self.pos += len(chunk)
        self.buf += chunk
        *lines, self.buf = self.buf.split(b"\n")
        out = []
        for ln in lines:
            if ln.strip():
                try:
                    out.append(json.loads(ln))
                except ValueError:
                    pass
        return out


# ----------------------------------------------------------------------------------------------
# The pytest plugin
# ----------------------------------------------------------------------------------------------

def item_kind(item) -> str | None:
    """Which guest an item needs: "systemd" (marked systemd), "vcan" (marked vcan), or None (host)."""
    if item.get_closest_marker(SYSTEMD_MARK) is not None:
        return "systemd"
    return "vcan" if item.get_closest_marker(MARK) is not None else None


def _forwarded_args(cfg) -> list[str]:
    """Host command-line options that change how tests behave, repeated for the guest's pytest."""
    out: list[str] = []
    args = list(cfg.invocation_params.args)
    for i, a in enumerate(args):
        nxt = args[i + 1] if i + 1 < len(args) else ""
        if a == "-p" and nxt.startswith("no:"):
            out += ["-p", nxt]
        elif a.startswith("-pno:"):
            out += ["-p", a[2:]]
    for w in dict.fromkeys(getattr(cfg.known_args_namespace, "pythonwarnings", None) or []):
        out += ["-W", w]
    for o in getattr(cfg.option, "override_ini", None) or []:
        out += ["-o", o]
    tb = getattr(cfg.option, "tbstyle", "auto")
    if tb and tb != "auto":
        out += [f"--tb={tb}"]
    if getattr(cfg.option, "showlocals", False):
        out += ["-l"]
    return out


class VcanGuestPlugin:
    """Registered by tests/conftest.py, once per guest kind ("vcan", "systemd"). On the host: decides the
    mode lazily and, in guest mode, runs that kind's items in a QEMU guest and reports their outcomes.
    In a guest of its kind: writes reports. In a guest of the other kind: does nothing."""

    def __init__(self, config, kind: str = "vcan"):
        self.config = config
        self.kind = kind
        self.passive = in_guest() and guest_kind() != kind
        self.in_guest = in_guest() and not self.passive
        self.decision: Decision | None = None
        self.run: GuestRun | None = None
        self.tail: ResultTail | None = None
        self.reports: dict[str, list[dict]] = {}
        self.done_ids: set[str] = set()
        self.started: set[str] = set()
        self.guest_meta: dict[str, Any] = {}
        self.n_vcan = 0
        self.n_native = 0
        self.measured: list[tuple[str, list]] = []
        self._out = None
        self._later: list[str] = []
        self._scheduled = False  # overlap: this guest is started by a thread, after the guest before it
        self._run_ready = threading.Event()

    # -- shared ---------------------------------------------------------------------------------
    def _mine(self, item) -> bool:
        return item_kind(item) == self.kind

    def _for_guest(self, item) -> bool:
        """Items of this kind that need the guest (an unconditional @skip is skipped on the host, no boot)."""
        return self._mine(item) and item.get_closest_marker("skip") is None

    def mode(self) -> Decision:
        if self.decision is None:
            if self.kind == "systemd":
                self.decision = resolve_systemd()
            else:
                self.decision, _, _ = resolve(create=True)
        return self.decision

    def _say(self, msg: str) -> None:
        if threading.current_thread() is not threading.main_thread():  # a guest started beside the tests
            self._later.append(msg)  # printed in the terminal summary (the terminal is the tests' now)
            return
        tr = self.config.pluginmanager.get_plugin("terminalreporter")
        capman = self.config.pluginmanager.get_plugin("capturemanager")
        if tr is None:
            return
        if capman is not None:
            with capman.global_and_fixture_disabled():
                tr.write_line(msg)
        else:
            tr.write_line(msg)

    # -- inside the guest -------------------------------------------------------------------------
    def _keep_wanted(self, config, items) -> None:
        if not os.environ.get(ENV_NODEIDS):
            return
        wanted = set(Path(os.environ[ENV_NODEIDS]).read_text().split("\n")) - {""}
        keep = [i for i in items if i.nodeid in wanted]
        drop = [i for i in items if i.nodeid not in wanted]
        if drop:
            config.hook.pytest_deselected(items=drop)
        items[:] = keep
        self._emit({"kind": "collected", "nodeids": [i.nodeid for i in keep],
                    "missing": sorted(wanted - {i.nodeid for i in keep})})

    def _emit(self, obj: dict) -> None:
        if not self.in_guest or not os.environ.get(ENV_RESULT):
            return
        if self._out is None:
            self._out = open(os.environ[ENV_RESULT], "a", encoding="utf-8")
        self._out.write(json.dumps(obj) + "\n")
        self._out.flush()

    def pytest_runtest_logstart(self, nodeid, location):
        if self.in_guest:
            self._emit({"kind": "start", "nodeid": nodeid})

    def pytest_runtest_logreport(self, report):
        if self.in_guest:
            data = self.config.hook.pytest_report_to_serializable(config=self.config, report=report)
            self._emit({"kind": "report", "nodeid": report.nodeid, "when": report.when, "data": data})

    def pytest_collectreport(self, report):
        if self.in_guest and report.failed:
            self._emit({"kind": "collecterror", "nodeid": report.nodeid, "text": str(report.longrepr)})

    def pytest_sessionfinish(self, session, exitstatus):
        if self.in_guest:
            self._emit({"kind": "finish", "exitstatus": int(exitstatus)})
            if self._out:
                self._out.close()
                self._out = None

    # -- on the host --------------------------------------------------------------------------------
    def _overlap(self) -> bool:
        # off by default: beside the host's suite a guest ran 4.5x slower (the host's SCHED_FIFO daemons and emulators
        # preempt qemu outright) and the whole took longer than one after the other (docs/tests.md)
        return not self.in_guest and not self.passive and os.environ.get("VVDYNO_GUEST_OVERLAP", "0") == "1"

    @pytest.hookimpl(trylast=True)
    def pytest_collection_modifyitems(self, session, config, items):  # noqa: F811 - the guest-side one is above
        if self.in_guest:
            self._keep_wanted(config, items)
            return
        if self._overlap():  # this kind's items last: the host's tests run while the guest works
            items[:] = [i for i in items if not self._mine(i)] + [i for i in items if self._mine(i)]

    def _wants_guest(self, session) -> bool:
        return self.run is None and any(self._for_guest(i) for i in session.items) and self.mode().mode == "guest"

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtestloop(self, session):
        """With overlap (the vcan plugin schedules both kinds): the first guest boots before the first test and
        runs its items while the host runs its own; the next guest boots when it is done -- one guest at a time
        beside the host's tests (two at once starved each other: a daemon start in the systemd guest took
        longer than its unit's start timeout)."""
        if self.kind != "vcan" or not self._overlap() or session.config.option.collectonly:
            return
        others = [session.config.pluginmanager.get_plugin("vvdyno-systemd-guest")]
        queue = [p for p in [self, *others] if isinstance(p, VcanGuestPlugin) and p._wants_guest(session)]
        if not queue:
            return
        queue[0]._start(session)
        rest = queue[1:]
        for p in rest:
            p._scheduled = True

        def chain() -> None:
            prev = queue[0].run
            for p in rest:
                if prev is not None:
                    prev.wait()
                try:
                    p._start(session)
                finally:
                    p._run_ready.set()
                prev = p.run

        if rest:
            threading.Thread(target=chain, name="guest-chain", daemon=True).start()

    def pytest_runtest_setup(self, item):
        if self.passive or not self._mine(item):
            return
        if self.in_guest:
            if self.kind == "vcan" and _iface_up("vcan0") is not True:
                pytest.fail("inside the QEMU guest but vcan0 is not up (see the guest console log)")
            if self.kind == "systemd" and not systemd_is_pid1():
                pytest.fail("inside the systemd guest but systemd is not PID 1 (see the guest console log)")
            return
        d = self.mode()
        if d.mode == "skip":
            if os.environ.get("VVDYNO_REQUIRE_GUEST_TESTS") == "1":  # CI (.ci/run): these tests must run
                pytest.fail(f"{self.kind} tests cannot run here and VVDYNO_REQUIRE_GUEST_TESTS=1: {d.reason}")
            pytest.skip(d.reason)
        self.n_native += d.mode == "native"

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_protocol(self, item, nextitem):
        if self.in_guest or self.passive or not self._for_guest(item) or self.mode().mode != "guest":
            return None
        self.n_vcan += 1
        if self.run is None:
            if self._scheduled:
                self._run_ready.wait()  # its turn after the guest before it (overlap)
            if self.run is None:
                self._start(item.session)
        reports = self._wait_for(item.nodeid)
        ihook = item.ihook
        ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
        if reports:
            for data in reports:
                ihook.pytest_runtest_logreport(report=self._report_from(data))
        else:
            for rep in self._synthetic(item):
                ihook.pytest_runtest_logreport(report=rep)
        ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
        # keep the host's SetupState in step, as runtestprotocol() would
        st = getattr(item.session, "_setupstate", None)
        if st is not None:
            st.teardown_exact(nextitem)
        if nextitem is None or not self._for_guest(nextitem):
            # without overlap, no host test runs while qemu eats both CPUs: wait for the guest to finish
            self._finish_run()
        return True

    def _start(self, session) -> None:
        cfg = self.config
        items = [i for i in session.items if self._for_guest(i)]
        paths = list(dict.fromkeys(str(i.path) for i in items))
        verbose = max(1, int(getattr(cfg.option, "verbose", 0) or 0))
        argv = [sys.executable, "-m", "pytest", *paths, "-p", "no:cacheprovider", "--color=no",
                "-" + "v" * verbose, "--rootdir", str(cfg.rootpath)]
        if cfg.inipath:
            argv += ["-c", str(cfg.inipath)]
        argv += _forwarded_args(cfg)
        extra_env = {}
        # Entry-point autoload makes pytest assertion-rewrite every module of every plugin's
        # distribution (all of hypothesis: ~30 s in the guest): load the host's plugins by module.
        plugins = [p for p, _dist in cfg.pluginmanager.list_plugin_distinfo()]
        if os.environ.get("VVDYNO_GUEST_AUTOLOAD") != "1" and all(inspect.ismodule(p) for p in plugins):
            extra_env["PYTEST_DISABLE_PLUGIN_AUTOLOAD"] = "1"
            for p in plugins:
                argv += ["-p", p.__name__]
        t0 = time.monotonic()
        self._say(f"\n{self.kind}: {self.mode().reason}; booting it for {len(items)} test(s) ...")
        try:
            run = start_guest(argv, cwd=str(cfg.rootpath), log=self._say, nodeids=[i.nodeid for i in items],
                              extra_env=extra_env, kind=self.kind)
        except Exception as e:  # noqa: BLE001 - reported on every item of this kind
            run = GuestRun(job=Path("."), console_log=Path("(none)"), result_path=Path("/nonexistent"), argv=argv)
            run.error = f"could not start the {self.kind} guest: {e}"
            run._finished.set()
            self.run = run
            return
        self.run = run
        self.tail = ResultTail(run.result_path)
        self._say(f"{self.kind}: guest console log: {run.console_log} (initramfs ready in {time.monotonic() - t0:.1f} s)")

    def _drain(self) -> None:
        if self.tail is None:
            return
        for rec in self.tail.poll():
            kind = rec.get("kind")
            if kind == "start":
                self.started.add(rec["nodeid"])
            elif kind == "report":
                self.reports.setdefault(rec["nodeid"], []).append(rec["data"])
                if rec.get("when") == "teardown":
                    self.done_ids.add(rec["nodeid"])
            else:
                self.guest_meta.setdefault(kind, []).append(rec)

    def _wait_for(self, nodeid: str) -> list[dict] | None:
        run = self.run
        assert run is not None
        while True:
            self._drain()
            if nodeid in self.done_ids:
                return self.reports[nodeid]
            if run.finished:
                self._drain()
                return self.reports.get(nodeid) if nodeid in self.done_ids else None
            run.wait(0.2)

    def _finish_run(self) -> None:
        if self.run is not None:
            self.run.wait()
            self._drain()

    def _report_from(self, data: dict):
        data = dict(data)
        if isinstance(data.get("longrepr"), list):
            data["longrepr"] = tuple(data["longrepr"])  # skip reasons: (path, lineno, reason)
        rep = self.config.hook.pytest_report_from_serializable(config=self.config, data=data)
        if rep.when == "call" and rep.user_properties:  # measurements a guest test recorded (record_property)
            self.measured.append((rep.nodeid, list(rep.user_properties)))
        if rep.failed and self.run is not None:
            rep.sections.append((f"{self.kind} guest", f"ran in the QEMU guest; console log: {self.run.console_log}"))
        return rep

    def _synthetic(self, item):
        from _pytest.reports import TestReport
        run = self.run
        assert run is not None
        partial = self.reports.get(item.nodeid, [])
        missing = [m for rec in self.guest_meta.get("collected", []) for m in rec.get("missing", [])]
        if item.nodeid in missing:
            why = "the guest did not collect this test (node id differs inside the guest?)"
        elif partial or item.nodeid in self.started:
            why = "the guest stopped while running this test"
        elif self.started or self.reports:
            why = "the guest stopped before this test started"
        else:
            why = "the guest produced no result for this test"
        if run.error:
            why += f": {run.error}"
        elif run.rc == 124:
            why += f": the guest's own time bound ({run.guest_timeout:.0f} s) expired"
        else:
            why += f" (guest exit status {run.rc})"
        errs = "".join(f"\n{r['text']}" for r in self.guest_meta.get("collecterror", []))
        msg = f"{self.kind} guest: {why}\nconsole log: {run.console_log}{errs}"
        if not self.reports:  # nothing ran at all: show how the guest ended
            try:
                tail = run.console_log.read_text(errors="replace").splitlines()[-25:]
                if tail:
                    msg += "\n--- last console lines ---\n" + "\n".join(tail)
            except OSError:
                pass
        kw = {k: 1 for k in item.keywords}
        now = time.time()
        return [TestReport(item.nodeid, item.location, kw, "passed", None, "setup", start=now, stop=now),
                TestReport(item.nodeid, item.location, kw, "failed", msg, "call", start=now, stop=now),
                TestReport(item.nodeid, item.location, kw, "passed", None, "teardown", start=now, stop=now)]

    def pytest_terminal_summary(self, terminalreporter):
        if self.in_guest or self.passive:
            return
        run = self.run
        if run is None:
            if self.n_native:
                terminalreporter.write_line(f"{self.kind}: {self.n_native} test(s) ran natively ({self.mode().reason})")
            elif self.decision is not None and self.decision.mode == "skip":
                terminalreporter.write_line(f"{self.kind}: tests skipped: {self.decision.reason}")
            return
        for msg in self._later:
            terminalreporter.write_line(msg)
        boot = f"booted in {run.boot_s:.1f} s" if run.boot_s is not None else "did not boot"
        ran = f"{self.n_vcan} tests in {run.run_s:.1f} s" if run.run_s is not None else f"{self.n_vcan} tests"
        line = (f"{self.kind} guest: {boot}, {ran} (qemu tcg, smp {run.smp}, {run.mem} MiB, kernel {run.kernel}); "
                f"console log: {run.console_log}")
        terminalreporter.write_sep("-", f"{self.kind} guest")
        terminalreporter.write_line(line)
        if run.error:
            terminalreporter.write_line(f"{self.kind} guest error: {run.error}", red=True)
        for nodeid, props in self.measured:
            terminalreporter.write_line(f"{self.kind} guest measured: {nodeid.split('::')[-1]}: "
                                        + ", ".join(f"{k}={v}" for k, v in props))

    def pytest_unconfigure(self, config):
        if self.run is not None and not self.run.finished:
            self.run.kill("pytest session ended before the guest finished")
            self.run.wait(10)


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------

def _cli_status() -> int:
    d, native, guest = resolve(create=False)
    print(f"mode: {d.mode}\nreason: {d.reason}")
    print(f"native: {'ok' if native.ok else 'no'} - {native.why}")
    g = guest or probe_guest()
    print(f"qemu: {g.qemu or '-'}\nbusybox (static): {g.busybox or '-'}")
    print(f"kernel: {g.kernel.version + ' in ' + str(g.kernel.root) if g.kernel else '-'}")
    print(f"cache: {cache_dir()} (writable work dir: {work_dir()})")
    if g.missing:
        print("guest missing: " + "; ".join(g.missing))
    return 0


def _cli_plugin_args() -> list[str]:
    """``-p module`` for every installed pytest11 entry point (see VcanGuestPlugin._start)."""
    if os.environ.get("VVDYNO_GUEST_AUTOLOAD") == "1":
        return []
    from importlib.metadata import entry_points
    out = []
    for ep in entry_points(group="pytest11"):
        out += ["-p", ep.value.split(":")[0].strip()]
    return out


def _cli_run(argv: list[str], extra_env: dict[str, str] | None = None, kind: str = "vcan") -> int:
    def tee(line: str) -> None:
        print(line, flush=True)
    run = start_guest(argv, cwd=os.getcwd(), tee=tee, log=lambda s: print(s, file=sys.stderr), extra_env=extra_env,
                      kind=kind)
    print(f"[vcan guest] console log: {run.console_log}", file=sys.stderr)
    try:
        run.wait()
    except KeyboardInterrupt:
        run.kill("interrupted")
        run.wait(10)
    boot = f"{run.boot_s:.1f} s" if run.boot_s is not None else "-"
    rs = f"{run.run_s:.1f} s" if run.run_s is not None else "-"
    print(f"[vcan guest] boot {boot}, command {rs}, rc {run.rc}"
          + (f", error: {run.error}" if run.error else ""), file=sys.stderr)
    return run.rc if run.rc is not None else 3


def main(args: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m tests.harness.vcan_guest", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("status", help="print which mode vcan tests would use, and why")
    sub.add_parser("build", help="build the initramfs into the cache now")
    p = sub.add_parser("run", help="boot the guest and run `python -m pytest ARGS` inside (cwd = here)")
    p.add_argument("--systemd", action="store_true", help="the systemd guest (systemd as PID 1)")
    p.add_argument("args", nargs=argparse.REMAINDER)
    p = sub.add_parser("exec", help="boot the guest and run COMMAND inside (cwd = here)")
    p.add_argument("--systemd", action="store_true", help="the systemd guest (systemd as PID 1)")
    p.add_argument("args", nargs=argparse.REMAINDER)
    ns = ap.parse_args(args)
    rest = [a for a in getattr(ns, "args", [])]
    if rest[:1] == ["--"]:
        rest = rest[1:]
    if ns.cmd == "status":
        return _cli_status()
    if ns.cmd == "build":
        g = probe_guest()
        if g.missing:
            print("missing: " + "; ".join(g.missing), file=sys.stderr)
            return 1
        assert g.kernel and g.busybox
        print(build_initramfs(g.kernel, g.busybox, log=print))
        return 0
    kind = "systemd" if getattr(ns, "systemd", False) else "vcan"
    if ns.cmd == "run":
        return _cli_run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *_cli_plugin_args(), *rest],
                        extra_env={"PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"} if os.environ.get(
                            "VVDYNO_GUEST_AUTOLOAD") != "1" else None, kind=kind)
    if not rest:
        ap.error("exec needs a command")
    return _cli_run(rest, kind=kind)


if __name__ == "__main__":
    sys.exit(main())
