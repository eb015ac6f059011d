#!/usr/bin/env bash
# Install what the vcan QEMU guest harness (tests/harness/vcan_guest.py) needs. Idempotent; run as root.
#
#   - apt packages: qemu-system-x86 (the emulator), busybox-static (initramfs userland), can-utils
#     (cansend/candump used by tests), iproute2 (ip link add ... type vcan), kmod (module autoload on
#     native hosts), systemd (booted as PID 1 in the systemd guest; the machines have 252 but do not run it).
#   - the Debian linux-image-<ver>-amd64 package, fetched with `apt-get download` and unpacked with
#     `dpkg -x` (NOT installed) into $VVDYNO_GUEST_CACHE/kernel/<ver>/ (default /var/cache/vvdyno-rt/guest).
#
# The initramfs is built later by the Python harness, on first use, into the same cache dir.
#
# Environment:
#   VVDYNO_GUEST_CACHE       cache dir (default /var/cache/vvdyno-rt/guest); keep it outside the repo
#   VVDYNO_GUEST_KERNEL_PKG  kernel package to fetch (default: what linux-image-amd64 depends on)
set -euo pipefail

CACHE="${VVDYNO_GUEST_CACHE:-/var/cache/vvdyno-rt/guest}"
PKGS=(qemu-system-x86 busybox-static can-utils iproute2 kmod systemd)

log() { echo "install-guest-deps: $*" >&2; }

if [ "$(id -u)" != 0 ]; then
    log "must run as root (apt-get install)"; exit 1
fi
export DEBIAN_FRONTEND=noninteractive

updated=0
apt_update() {
    if [ "$updated" = 0 ]; then apt-get update -qq; updated=1; fi
}

missing=()
for p in "${PKGS[@]}"; do
    if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
        missing+=("$p")
    fi
done
if [ "${#missing[@]}" -gt 0 ]; then
    log "installing ${missing[*]}"
    apt_update
    apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
    log "apt packages already installed: ${PKGS[*]}"
fi

resolve_kernel_pkg() {
    apt-cache depends linux-image-amd64 2>/dev/null \
        | awk '/Depends: linux-image-[0-9].*-amd64$/ {print $2; exit}'
}

KPKG="${VVDYNO_GUEST_KERNEL_PKG:-}"
if [ -z "$KPKG" ]; then
    KPKG="$(resolve_kernel_pkg || true)"
    if [ -z "$KPKG" ]; then apt_update; KPKG="$(resolve_kernel_pkg || true)"; fi
fi
if [ -z "$KPKG" ]; then
    if ls -d "$CACHE"/kernel/*/.complete >/dev/null 2>&1; then
        log "cannot resolve linux-image-amd64 (offline?); keeping the cached kernel(s):"
        ls "$CACHE/kernel" >&2
        exit 0
    fi
    log "cannot resolve the linux-image-amd64 dependency and no kernel is cached"; exit 1
fi

KVER="${KPKG#linux-image-}"          # e.g. 6.1.0-58-amd64
KDIR="$CACHE/kernel/$KVER"
if [ -f "$KDIR/.complete" ]; then
    log "kernel $KPKG already unpacked in $KDIR"
    exit 0
fi

mkdir -p "$CACHE/kernel"
tmp="$(mktemp -d "$CACHE/kernel/.dl.XXXXXX")"
trap 'rm -rf "$tmp"' EXIT
chmod 755 "$tmp"
log "downloading $KPKG"
# apt-get download drops privileges to _apt when it can write the target dir; as root it also works
# (with a harmless 'unsandboxed' notice).
chown _apt "$tmp" 2>/dev/null || true
if ! (cd "$tmp" && apt-get download -qq "$KPKG"); then
    apt_update
    (cd "$tmp" && apt-get download -qq "$KPKG")
fi
deb="$(ls "$tmp"/*.deb)"
log "unpacking $(basename "$deb") (dpkg -x, not installed)"
dpkg -x "$deb" "$tmp/root"
[ -e "$tmp/root/boot/vmlinuz-$KVER" ] || { log "no boot/vmlinuz-$KVER in $deb"; exit 1; }
[ -d "$tmp/root/lib/modules/$KVER" ] || { log "no lib/modules/$KVER in $deb"; exit 1; }
dpkg-deb -f "$deb" Package Version > "$tmp/root/.complete"
rm -rf "$KDIR"
mv "$tmp/root" "$KDIR"
log "kernel ready: $KDIR ($(tr '\n' ' ' < "$KDIR/.complete"))"
