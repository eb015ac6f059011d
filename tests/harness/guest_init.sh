#!/bin/busybox sh
# /init of the vcan QEMU guest's initramfs (copied in by tests/harness/vcan_guest.py; editing this file
# rebuilds the initramfs on next use). Runs under busybox, as PID 1, before switch_root.
#
#   1. insmod the modules listed in /modules.list (dependency order, computed by the harness):
#      virtio + 9p transport, 9p fs, can, can-raw, can-bcm, vcan, ...
#   2. mount the host root (qemu -fsdev local,path=/) over 9p at /mnt: the guest sees the host's Python,
#      site-packages and checkout at the same paths
#   3. give the new root its own /proc /sys /dev (moved), a tmpfs /tmp, /run and /dev/shm, devpts;
#      /tmp is a guest-private tmpfs (fast, and guest tests cannot clobber the host's /tmp), unless the
#      checkout, interpreter or job dir live under /tmp (vvdyno_tmp=host): then /tmp stays the host's
#      and stage2 points TMPDIR at the guest-private tmpfs /run/tmp
#   4. bring up lo and create vcan0
#   5. switch_root into the host root and run $vvdyno_job/stage2.sh (written per run by the harness)
#      with the host's /bin/sh; stage2 runs the tests and powers off.
#   systemd mode (vvdyno_mode=systemd): the host root over 9p is the read-only lower layer of an overlayfs
#      with a tmpfs upper (the guest may install units and write /etc, /var, /opt without touching the
#      host), the run's job dir is bind-mounted through so results reach the host, the files in
#      $vvdyno_job/root/ (the runner units; a tmpfiles override so boot does not empty /tmp, where a
#      checkout may live) are copied over the overlay's root, and systemd 252 boots as PID 1 into
#      vvdyno-guest.target, whose one service runs stage2.sh (vcan0 is left to the units under test).
# Kernel command line: vvdyno_job=<host dir of this run>  vvdyno_9pcache=<none|loose|mmap>
#                      vvdyno_tmp=<tmpfs|host>  vvdyno_mode=<plain|systemd>

export PATH=/bin
/bin/busybox --install -s /bin

say() { echo "vvdyno-guest: $*"; }
die() {
    say "FATAL: $*"
    echo o > /proc/sysrq-trigger   # power off now: qemu exits, the host reports the failure
    sleep 5
    exit 1                          # PID 1 exits -> panic=-1 -> reboot -> qemu -no-reboot exits
}

mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev

job=""; p9cache=none; tmpmode=tmpfs; mode=plain
for arg in $(cat /proc/cmdline); do
    case "$arg" in
        vvdyno_job=*) job="${arg#vvdyno_job=}" ;;
        vvdyno_9pcache=*) p9cache="${arg#vvdyno_9pcache=}" ;;
        vvdyno_tmp=*) tmpmode="${arg#vvdyno_tmp=}" ;;
        vvdyno_mode=*) mode="${arg#vvdyno_mode=}" ;;
    esac
done
[ -n "$job" ] || die "no vvdyno_job= on the kernel command line"

for m in $(cat /modules.list); do
    insmod "/lib/modules/$m" || die "insmod $m failed"
done

if [ "$mode" = systemd ]; then
    mkdir -p /lower /rw
    mount -t 9p -o "trans=virtio,version=9p2000.L,msize=512000,cache=$p9cache" host0 /lower \
        || die "9p mount of the host root failed"
    mount -t tmpfs -o mode=0755,size=50% tmpfs /rw || die "tmpfs for the overlay's upper layer"
    mkdir -p /rw/upper /rw/work
    mount -t overlay overlay -o "lowerdir=/lower,upperdir=/rw/upper,workdir=/rw/work" /mnt \
        || die "overlayfs over the host root failed"
    [ -f "/lower$job/stage2.sh" ] || die "no $job/stage2.sh on the host root"
    mount --bind "/lower$job" "/mnt$job" || die "bind mount of the job dir"
    mount -t tmpfs -o mode=0755 tmpfs /mnt/run || die "tmpfs on /run"
    cp -a "/mnt$job/root/." /mnt/ || die "copy of the guest's files (runner units, tmpfiles override)"
    mount --move /proc /mnt/proc || die "move /proc"
    mount --move /sys /mnt/sys || die "move /sys"
    mount --move /dev /mnt/dev || die "move /dev"
    ip link set lo up || die "lo up"
    say "init done (systemd), uptime $(cut -d' ' -f1 /mnt/proc/uptime) s"
    exec switch_root /mnt /lib/systemd/systemd --unit=vvdyno-guest.target
fi

mount -t 9p -o "trans=virtio,version=9p2000.L,msize=512000,cache=$p9cache" host0 /mnt \
    || die "9p mount of the host root failed"
[ -x /mnt/bin/sh ] || die "host root over 9p has no /bin/sh"
[ -f "/mnt$job/stage2.sh" ] || die "no $job/stage2.sh on the host root"

mount -t tmpfs -o mode=0755 tmpfs /mnt/run || die "tmpfs on /run"
mkdir -p -m 1777 /mnt/run/tmp
if [ "$tmpmode" = tmpfs ]; then
    mount -t tmpfs -o mode=1777,size=50% tmpfs /mnt/tmp || die "tmpfs on /tmp"
fi
mount --move /proc /mnt/proc || die "move /proc"
mount --move /sys /mnt/sys || die "move /sys"
mount --move /dev /mnt/dev || die "move /dev"
mkdir -p /mnt/dev/shm /mnt/dev/pts
mount -t tmpfs -o mode=1777 tmpfs /mnt/dev/shm || die "tmpfs on /dev/shm"
mount -t devpts -o mode=0620,ptmxmode=0666 devpts /mnt/dev/pts || say "warning: devpts mount failed"

ip link set lo up || die "lo up"
# stage2 retries with the host's iproute2 if busybox ip cannot do it
ip link add dev vcan0 type vcan && ip link set vcan0 up || say "warning: busybox could not create vcan0"

say "init done, uptime $(cut -d' ' -f1 /mnt/proc/uptime) s"
exec switch_root /mnt /bin/sh "$job/stage2.sh"
