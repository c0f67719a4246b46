#!/usr/bin/env python3
"""The SocketCAN test bed behind ``scripts/with-vcan``: runs a command with vcan0 and vcan1 up
on a real Linux CAN stack, choosing the first backend that works on this host.

Backends, in order of preference:

``native``  vcan0/vcan1 already exist, or this kernel has vcan and we are root: CMD runs here.
``uml``     User-Mode Linux (Debian's ``user-mode-linux``), host filesystem as its root
            (hostfs). Fast, but UML 6.1 cannot boot on CPUs whose XSAVE area is larger than
            it expects (AVX-512, AMX): a probe boot decides, cached per machine and kernel.
``vm``      QEMU with Debian's ``linux-image-amd64`` kernel, the host's root filesystem over
            virtio-9p, its own tiny initramfs (busybox-static and the virtio/9p modules).
            KVM when a short probe boots (cached), software emulation (TCG) otherwise.

Standard library only: it runs before the project's venv exists. Everything that touches the
host goes through :class:`Host`, so the unit tests drive the selection with faked probes.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import hashlib
import json
import math
import os
import re
import shlex
import shutil
import stat
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

IFACES = ("vcan0", "vcan1")
BACKENDS = ("native", "uml", "vm")
# Time scale the HIL tests apply to their periods and deadlines (KRANG_HIL_TIME_SCALE): a
# guest that runs Python 20-40x slower checks the same timing relations in stretched time.
# UML 3 (was 2): on a 2-core host half as fast as the one 2 was set on, the daemon's tests
# in the one-CPU guest saw their I/O thread held up 77 ms (unscaled), drive start-ups timed
# out after a fault reset
# TCG 30 (was 20): a guest whose probe said 16.4x slower failed 2 daemon tests at 20, its
# virtual Krang 19 times hopelessly behind (5,978 frames lost), the suite 2,092 s
TIME_SCALE = {"native": 1.0, "uml": 3.0, "vm-kvm": 1.0, "vm-tcg": 30.0}
PROBE_TIMEOUT_S = {"uml": 60.0, "vm-kvm": 20.0}
DEFAULT_TIMEOUT_S = 50 * 60.0  # the guest is ended after this, well inside CI's 90 minutes
# A guest that has not started CMD this long after its monitor started is taken as hung at boot,
# ended and booted once more. A TCG boot with its speed probe takes about 20 s; one in a CI run
# printed nothing for 18 min (qemu busy at 177% CPU) until the whole run's timeout.
DEFAULT_BOOT_TIMEOUT_S = 300.0
BOOT_ATTEMPTS = 2
STARTED = "started"  # the file the guest creates in its work directory as it starts CMD
PROBE_VERSION = "2"  # part of the cache key: a changed probe is paid again
# Modules the VM's initramfs loads to reach its root filesystem (dependencies resolved from
# modules.dep); the CAN modules are loaded later from the host tree by modprobe.
VM_BOOT_MODULES = ("virtio_pci", "9pnet_virtio", "9p")
VM_CAN_MODULES = ("can_raw", "can_bcm", "vcan")


# Under software emulation the guest's speed is the host's times a factor that varies from
# host to host and from boot to boot (this probe: 13.8x and 19x on one 2-core AVX-512 host;
# a CI host's guest ran the HIL tests in 972-1018 s where others took 500-770, and at scale
# 10 its daemon tests saw drives lost for 2.5 s, fault resets that never ended and frames
# lost). So the scale follows the guest's measured speed: one unit of scale per
# GUEST_SLOWDOWN_PER_SCALE of slowdown, never below the backend's TIME_SCALE (TCG: 30, was
# 20 and 10), at most MAX_TIME_SCALE. The probe is a poor predictor of the suite's speed:
# 35x passed at 23.5 and 16.4x failed at 20 (2026-12-21, an AVX-512 host), so the floor
# carries the margin.
# (12 and 1.5x gave 12.5 for a guest 18.1x slower, and there the fault-reset test failed:
# the virtual Krang 143 times hopelessly behind. The suite's time barely grows with the
# scale, its fixed costs dominate: 791-836 s at 12.5-23.5.)
GUEST_SLOWDOWN_PER_SCALE = 1.0
MAX_TIME_SCALE = 45.0


def speed_probe_s(repeats: int = 5) -> float:
    """Seconds this interpreter takes for a fixed piece of pure-Python work (dict, float
    and call traffic, as the daemon's I/O thread does), the fastest of ``repeats``."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        acc: dict[int, float] = {}
        for i in range(60_000):
            acc[i & 255] = acc.get(i & 255, 0.0) * 0.5 + math.sqrt(i)
        best = min(best, time.perf_counter() - t0)
    return best


def guest_time_scale(guest_s: float, host_s: float, base: float) -> float:
    """The HIL time scale for a guest whose speed probe took ``guest_s`` s where the host's
    took ``host_s`` s: ``base`` or more, in steps of 0.5."""
    slowdown = guest_s / host_s
    halves = math.ceil(round(2 * slowdown / GUEST_SLOWDOWN_PER_SCALE, 6))
    return min(MAX_TIME_SCALE, max(base, halves / 2))


def say(msg: str) -> None:
    print(f"with-vcan: {msg}", file=sys.stderr, flush=True)


@dataclass
class Verdict:
    """Outcome of one backend's probe: usable or not, why, and what the probe cost."""

    ok: bool
    why: str
    cost_s: float = 0.0
    cached: bool = False
    detail: dict[str, str] = field(default_factory=dict)


@dataclass
class GuestResult:
    rc: int
    tail: list[str]
    timed_out: bool = False
    wall_s: float = 0.0
    boot_hung: bool = False  # ended before CMD started (timed_out is then True as well)


class Host:
    """The real machine: every probe and every command of the test bed goes through here."""

    def is_root(self) -> bool:
        return os.geteuid() == 0

    def which(self, cmd: str) -> str | None:
        return shutil.which(cmd)

    def iface_exists(self, name: str) -> bool:
        return Path("/sys/class/net", name).exists()

    def run(self, argv: Sequence[str], timeout: float = 30.0) -> int:
        try:
            return subprocess.run(list(argv), stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, timeout=timeout).returncode
        except (OSError, subprocess.TimeoutExpired):
            return 127

    def exists(self, path: str) -> bool:
        return os.path.exists(path)

    def kvm_usable(self) -> bool:
        return os.access("/dev/kvm", os.R_OK | os.W_OK)

    def machine_key(self) -> str:
        """Machine id, host kernel and CPU flags: a verdict holds while all three hold."""
        parts = [PROBE_VERSION, os.uname().release]
        for p in ("/etc/machine-id", "/var/lib/dbus/machine-id"):
            try:
                parts.append(Path(p).read_text().strip())
                break
            except OSError:
                continue
        try:
            flags = re.search(r"^flags\s*:\s*(.*)$", Path("/proc/cpuinfo").read_text(), re.M)
            parts.append(flags.group(1) if flags else "")
        except OSError:
            pass
        return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]

    def boot(self, backend: str, cmd: Sequence[str], timeout_s: float, *, quiet: bool,
             accel: str = "tcg", boot_timeout_s: float | None = None) -> GuestResult:
        if backend == "uml":
            return boot_uml(cmd, timeout_s, quiet=quiet, boot_timeout_s=boot_timeout_s)
        return boot_vm(cmd, timeout_s, quiet=quiet, accel=accel, boot_timeout_s=boot_timeout_s)


class VerdictCache:
    """Probe verdicts of the slow backends, one JSON file per machine key."""

    def __init__(self, directory: Path, key: str) -> None:
        self.path = directory / f"verdicts-{key}.json"

    def get(self, name: str) -> Verdict | None:
        try:
            d = json.loads(self.path.read_text())[name]
        except (OSError, ValueError, KeyError, TypeError):
            return None
        return Verdict(bool(d["ok"]), str(d["why"]), float(d.get("cost_s", 0.0)), cached=True)

    def put(self, name: str, v: Verdict) -> None:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            data = {}
        data[name] = {"ok": v.ok, "why": v.why, "cost_s": round(v.cost_s, 2)}
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(json.dumps(data, indent=1))
            tmp.replace(self.path)
        except OSError as e:  # a read-only home must not stop the tests
            say(f"cannot cache the probe verdict in {self.path}: {e}")


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "krang-hw" / "with-vcan"


# ---------------------------------------------------------------------------------- probes


def probe_native(host: Host) -> Verdict:
    if all(host.iface_exists(i) for i in IFACES):
        return Verdict(True, f"{', '.join(IFACES)} already exist")
    if not host.is_root():
        return Verdict(False, "no vcan0/vcan1 and not root, so they cannot be created")
    if host.which("ip") is None:
        return Verdict(False, "the `ip` command is missing (apt-get install iproute2)")
    host.run(["modprobe", "vcan"])
    for i in IFACES:
        if not host.iface_exists(i) and host.run(["ip", "link", "add", "dev", i,
                                                   "type", "vcan"]) != 0:
            return Verdict(False, "this kernel has no vcan module (no CAN support)")
        if host.run(["ip", "link", "set", i, "up"]) != 0:
            return Verdict(False, f"cannot bring {i} up")
    return Verdict(True, f"created {', '.join(IFACES)} on this kernel")


def uml_modules_dir(host: Host) -> str | None:
    base = "/usr/lib/uml/modules"
    try:
        versions = sorted(os.listdir(base), key=_version_key)
    except OSError:
        return None
    for v in reversed(versions):
        d = f"{base}/{v}/kernel"
        if host.exists(f"{d}/drivers/net/can/vcan.ko"):
            return d
    return None


def uml_kernel() -> str:
    return os.environ.get("KRANG_UML_KERNEL", "/usr/bin/linux.uml")


def probe_uml(host: Host, cache: VerdictCache | None, timeout_s: float) -> Verdict:
    if not host.exists(uml_kernel()):
        return Verdict(False, f"{uml_kernel()} missing (apt-get install user-mode-linux)")
    if uml_modules_dir(host) is None:
        return Verdict(False, "no CAN modules under /usr/lib/uml/modules")
    if host.which("insmod") is None:
        return Verdict(False, "insmod missing (apt-get install kmod)")
    return _probe_boot(host, cache, "uml", timeout_s)


def vm_kernel(host: Host) -> tuple[str, str] | None:
    """The newest /boot/vmlinuz-V whose modules include vcan: (image path, version)."""
    override = os.environ.get("KRANG_VM_KERNEL")
    if override:
        m = re.search(r"vmlinuz-(.+)$", override)
        return (override, m.group(1)) if m else None
    try:
        names = os.listdir("/boot")
    except OSError:
        return None
    versions = sorted((n[len("vmlinuz-"):] for n in names if n.startswith("vmlinuz-")),
                      key=_version_key)
    for v in reversed(versions):
        if _find_module(Path(f"/lib/modules/{v}"), "vcan") is not None:
            return f"/boot/vmlinuz-{v}", v
    return None


def probe_vm(host: Host, cache: VerdictCache | None, timeout_s: float) -> Verdict:
    qemu = host.which("qemu-system-x86_64")
    if qemu is None:
        return Verdict(False, "qemu-system-x86_64 missing (apt-get install qemu-system-x86)")
    k = vm_kernel(host)
    if k is None:
        return Verdict(False, "no /boot/vmlinuz-* with CAN modules (apt-get install "
                              "linux-image-amd64)")
    if not _is_static_busybox():
        return Verdict(False, "no static busybox for the initramfs (apt-get install "
                              "busybox-static)")
    if host.kvm_usable():
        v = _probe_boot(host, cache, "vm-kvm", timeout_s)
        if v.ok:
            return Verdict(True, f"kernel {k[1]}, KVM ({v.why})", v.cost_s, v.cached,
                           {"accel": "kvm"})
        why_not_kvm = f"KVM probe failed: {v.why}"
    else:
        why_not_kvm = "/dev/kvm not usable"
    return Verdict(True, f"kernel {k[1]}, software emulation (TCG; {why_not_kvm})",
                   0.0, False, {"accel": "tcg"})


def _probe_boot(host: Host, cache: VerdictCache | None, name: str, timeout_s: float) -> Verdict:
    if cache is not None:
        v = cache.get(name)
        if v is not None:
            return v
    t0 = time.monotonic()
    backend, accel = ("uml", "tcg") if name == "uml" else ("vm", "kvm")
    res = host.boot(backend, ["true"], timeout_s, quiet=True, accel=accel)
    cost = time.monotonic() - t0
    if res.rc == 0:
        v = Verdict(True, f"probe boot ran `true` in {cost:.1f} s", cost)
    else:
        last = next((ln for ln in reversed(res.tail) if ln.strip()), "no console output")
        how = f"hung for {timeout_s:.0f} s" if res.timed_out else f"exit {res.rc}"
        v = Verdict(False, f"probe boot failed ({how}): {last.strip()[:160]}", cost)
    if cache is not None:
        cache.put(name, v)
    return v


# ------------------------------------------------------------------------------- selection


@dataclass
class Choice:
    backend: str  # native | uml | vm
    verdict: Verdict
    passed_over: list[tuple[str, Verdict]]

    @property
    def kind(self) -> str:
        if self.backend == "vm":
            return f"vm-{self.verdict.detail.get('accel', 'tcg')}"
        return self.backend


Probe = Callable[[], Verdict]


def select(probes: dict[str, Probe], forced: str | None = None,
           tell: Callable[[str], None] = say) -> Choice | None:
    """The first backend whose probe passes, in BACKENDS order (or only ``forced``); one line
    per backend passed over, saying why, and one for the choice."""
    order = [forced] if forced else [b for b in BACKENDS if b in probes]
    passed: list[tuple[str, Verdict]] = []
    for name in order:
        v = probes[name]()
        cost = f"; probe {v.cost_s:.1f} s" if v.cost_s >= 0.05 else ""
        cached = " (cached verdict)" if v.cached else ""
        if v.ok:
            tell(f"backend {name}: {v.why}{cached}")
            return Choice(name, v, passed)
        tell(f"backend {name} passed over: {v.why}{cached}{cost}")
        passed.append((name, v))
    return None


def real_probes(host: Host, cache: VerdictCache | None) -> dict[str, Probe]:
    return {
        "native": lambda: probe_native(host),
        "uml": lambda: probe_uml(host, cache, PROBE_TIMEOUT_S["uml"]),
        "vm": lambda: probe_vm(host, cache, PROBE_TIMEOUT_S["vm-kvm"]),
    }


# ---------------------------------------------------------------------------------- guests


def _version_key(v: str) -> list[object]:
    return [int(p) if p.isdigit() else p for p in re.split(r"[.-]", v)]


def _is_static_busybox(path: str = "/bin/busybox") -> bool:
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return False
    return head[:4] == b"\x7fELF" and b"/lib64/ld-linux" not in head


def _guest_script(work: Path, *, modules: str, mount_dev: bool, poweroff: str) -> str:
    """PID 1 of the guest once its root is the host's filesystem: mounts, CAN modules, the
    interfaces, then CMD with the caller's environment and directory; its exit status is
    written to work/rc. With mount_dev (the VM), /dev is the guest's own and temporary files
    go to a tmpfs (TMPDIR): 9p cannot truncate an open, unlinked file, which pytest's output
    capture does."""
    dev = ""
    tmp = ""
    if mount_dev:
        dev = "mount -t devtmpfs dev /dev 2>/dev/null; mkdir -p /dev/pts\n"
        tmp = "mkdir -p /dev/shm/tmp && export TMPDIR=/dev/shm/tmp\n"
    # the host's interpreter: the speed the guest's is measured against
    scale_cmd = (f"{shlex.quote(sys.executable)} {shlex.quote(str(Path(__file__).resolve()))}"
                 " --guest-time-scale")
    return f"""#!/bin/bash
mount -t proc proc /proc
mount -t sysfs sys /sys
{dev}mkdir -p /dev/shm && mount -t tmpfs tmpfs /dev/shm   # zenoh needs shared memory
{modules}
ip link set lo up
for i in {' '.join(IFACES)}; do ip link add dev $i type vcan && ip link set $i up; done
set -a; . {shlex.quote(str(work / 'env'))} 2>/dev/null; set +a
if [ -n "${{KRANG_HIL_HOST_PROBE_S:-}}" ]; then
  s=$({scale_cmd}) && export KRANG_HIL_TIME_SCALE="$s"
fi
{tmp}cd {shlex.quote(os.getcwd())}
: > {shlex.quote(str(work / STARTED))}
bash -c "$(cat {shlex.quote(str(work / 'cmd'))})" </dev/null
echo $? > {shlex.quote(str(work / 'rc'))}
sync
{poweroff}
"""


def _prepare_work(cmd: Sequence[str]) -> Path:
    work = Path(tempfile.mkdtemp(prefix="with-vcan.", dir=os.environ.get("TMPDIR", "/tmp")))
    env = "".join(f"export {k}={shlex.quote(v)}\n" for k, v in os.environ.items()
                  if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k))
    (work / "env").write_text(env)
    (work / "cmd").write_text(" ".join(shlex.quote(c) for c in cmd))
    (work / "rc").write_text("125\n")  # stays if the guest dies before CMD ends
    return work


def _run_guest(argv: Sequence[str], work: Path, timeout_s: float, *, quiet: bool,
               name: str, boot_timeout_s: float | None = None) -> GuestResult:
    """Runs the guest's monitor process, echoing its console (unless quiet) and keeping the
    last lines; ends it after timeout_s, or after boot_timeout_s if CMD has not started by
    then (work/STARTED missing). CMD's status comes from work/rc."""
    tail: collections.deque[str] = collections.deque(maxlen=25)
    t0 = time.monotonic()
    proc = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)
    assert proc.stdout is not None
    out = proc.stdout

    def pump() -> None:
        # chunks, not lines: pytest's progress dots come without a newline
        partial = ""
        while chunk := os.read(out.fileno(), 4096):
            text = chunk.decode("utf-8", errors="replace").replace("\r", "")
            if not quiet:
                sys.stdout.write(text)
                sys.stdout.flush()
            *lines, partial = (partial + text).split("\n")
            tail.extend(lines)
        if partial:
            tail.append(partial)

    th = threading.Thread(target=pump, daemon=True)
    th.start()
    timed_out = boot_hung = False
    started = False
    while proc.poll() is None:
        waited = time.monotonic() - t0
        started = started or (work / STARTED).exists()
        boot_hung = (boot_timeout_s is not None and not started and waited >= boot_timeout_s)
        if waited >= timeout_s or boot_hung:
            timed_out = True
            seen = list(tail)  # the guest's last words, not the monitor's reply to our signal
            _kill_group(proc)
            break
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=min(0.5, max(timeout_s - waited, 0.01)))
    th.join(timeout=5.0)
    if timed_out:
        tail = collections.deque(seen, maxlen=tail.maxlen)
    wall = time.monotonic() - t0
    try:
        rc = int((work / "rc").read_text().strip() or "125")
    except (OSError, ValueError):
        rc = 125
    if timed_out:
        rc = 124
    elif rc == 125 and not quiet:
        say(f"the {name} guest ended before CMD finished (monitor exit {proc.returncode})")
    return GuestResult(rc, list(tail), timed_out, wall, boot_hung)


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(proc.pid, 15)
        proc.wait(timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        with contextlib.suppress(OSError):
            os.killpg(proc.pid, 9)
        proc.wait()


def boot_uml(cmd: Sequence[str], timeout_s: float, *, quiet: bool,
             boot_timeout_s: float | None = None) -> GuestResult:
    moddir = uml_modules_dir(Host())
    work = _prepare_work(cmd)
    try:
        # dependency order (modules.dep): crc-ccitt, ipv6 (zenoh listens on IPv6), can, ...
        mods = ("lib/crc-ccitt net/ipv6/ipv6 net/can/can net/can/can-raw net/can/can-bcm "
                "drivers/net/can/dev/can-dev drivers/net/can/vcan")
        load = (f'for m in {mods}; do insmod "{moddir}/$m.ko" || '
                '{ echo "with-vcan(guest): insmod $m failed" >&2; poweroff -f; }; done')
        init = work / "init"
        init.write_text(_guest_script(work, modules=load, mount_dev=False, poweroff="poweroff -f"))
        init.chmod(0o755)
        argv = [uml_kernel(), f"mem={os.environ.get('KRANG_GUEST_MEM', '1536M')}",
                "root=/dev/root", "rootfstype=hostfs", "rootflags=/", "rw", f"init={init}",
                "con=null", "con0=fd:0,fd:1", "quiet", "loglevel=0"]
        return _run_guest(argv, work, timeout_s, quiet=quiet, name="uml",
                          boot_timeout_s=boot_timeout_s)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _find_module(moddir: Path, name: str) -> str | None:
    """Path (relative to moddir) of module ``name`` ('-' and '_' alike) from modules.dep."""
    want = name.replace("-", "_")
    try:
        for line in (moddir / "modules.dep").read_text().splitlines():
            path = line.split(":", 1)[0]
            base = os.path.basename(path).split(".ko")[0]
            if base.replace("-", "_") == want:
                return path
    except OSError:
        return None
    return None


def _module_closure(moddir: Path, names: Sequence[str]) -> list[str]:
    """Module paths needed for ``names``, dependencies first (modules.dep order)."""
    deps: dict[str, list[str]] = {}
    for line in (moddir / "modules.dep").read_text().splitlines():
        path, _, rest = line.partition(":")
        deps[path] = rest.split()
    order: list[str] = []

    def visit(p: str) -> None:
        if p in order:
            return
        for d in reversed(deps.get(p, [])):  # modules.dep lists the deepest last
            visit(d)
        order.append(p)

    for n in names:
        p = _find_module(moddir, n)
        if p is None:
            raise FileNotFoundError(f"module {n} not in {moddir}/modules.dep")
        visit(p)
    return order


def _read_module(path: Path) -> bytes:
    data = path.read_bytes()
    if path.suffix == ".xz":
        import lzma
        return lzma.decompress(data)
    if path.suffix == ".gz":
        import gzip
        return gzip.decompress(data)
    if path.suffix == ".zst":
        raise OSError(f"{path}: zstd-compressed modules are not supported; use an .xz/.ko "
                      "kernel")
    return data


def _cpio_newc(entries: list[tuple[str, int, bytes]]) -> bytes:
    """A newc cpio archive (the initramfs format) of (name, mode, data) entries."""
    out = bytearray()

    def add(name: str, mode: int, data: bytes, ino: int) -> None:
        nb = name.encode() + b"\0"
        fields = [ino, mode, 0, 0, 1, 0, len(data), 0, 0, 0, 0, len(nb), 0]
        out.extend(b"070701" + b"".join(b"%08X" % f for f in fields) + nb)
        out.extend(b"\0" * (-len(out) % 4))
        out.extend(data)
        out.extend(b"\0" * (-len(out) % 4))

    for i, (name, mode, data) in enumerate(entries, start=1):
        add(name, mode, data, i)
    add("TRAILER!!!", 0, b"", 0)
    return bytes(out)


def build_initramfs(version: str, guest_init: Path) -> bytes:
    """busybox, the virtio/9p modules and an /init that mounts the host's / over 9p and
    switches to guest_init."""
    moddir = Path(f"/lib/modules/{version}")
    mods = _module_closure(moddir, VM_BOOT_MODULES)
    d, f, x = stat.S_IFDIR | 0o755, stat.S_IFREG | 0o644, stat.S_IFREG | 0o755
    entries: list[tuple[str, int, bytes]] = [(n, d, b"") for n in
                                             ("bin", "dev", "proc", "sys", "mod", "newroot")]
    entries.append(("bin/busybox", x, Path("/bin/busybox").read_bytes()))
    names = []
    for i, m in enumerate(mods):
        n = f"mod/{i:02d}.ko"
        entries.append((n, f, _read_module(moddir / m)))
        names.append(f"/{n}")
    init = f"""#!/bin/busybox sh
/bin/busybox mount -t proc proc /proc
/bin/busybox mount -t devtmpfs dev /dev
for m in {' '.join(names)}; do
    /bin/busybox insmod $m || echo "with-vcan(initramfs): insmod $m failed"
done
/bin/busybox mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000,cache=loose \
    hostroot /newroot || {{
    echo "with-vcan(initramfs): cannot mount the host's root over 9p"; /bin/busybox poweroff -f; }}
/bin/busybox umount /proc
/bin/busybox umount /dev
exec /bin/busybox switch_root /newroot {guest_init}
"""
    entries.append(("init", x, init.encode()))
    return _cpio_newc(entries)


def boot_vm(cmd: Sequence[str], timeout_s: float, *, quiet: bool, accel: str,
            boot_timeout_s: float | None = None) -> GuestResult:
    k = vm_kernel(Host())
    if k is None:
        raise RuntimeError("no kernel for the VM backend")
    image, version = k
    work = _prepare_work(cmd)
    try:
        mods = " ".join(VM_CAN_MODULES)
        load = (f'for m in ipv6 {mods}; do modprobe "$m" || '
                '{ echo "with-vcan(guest): modprobe $m failed"; }; done')
        init = work / "init"
        init.write_text(_guest_script(work, modules=load, mount_dev=True,
                                      poweroff="/bin/busybox poweroff -f"))
        init.chmod(0o755)
        (work / "initramfs").write_bytes(build_initramfs(version, init))
        cpus = str(min(os.cpu_count() or 1, 4))
        accel_args = (["-accel", "kvm", "-cpu", "host"] if accel == "kvm"
                      else ["-accel", "tcg,thread=multi", "-cpu", "max"])
        argv = ["qemu-system-x86_64", *accel_args, "-machine", "q35", "-smp", cpus,
                "-m", os.environ.get("KRANG_GUEST_MEM", "3G"), "-nodefaults", "-no-reboot",
                "-display", "none", "-serial", "stdio", "-kernel", image,
                "-initrd", str(work / "initramfs"),
                "-append", "console=ttyS0 quiet loglevel=3 panic=-1 rw",
                "-fsdev", "local,id=hostroot,path=/,security_model=none,multidevs=remap",
                "-device", "virtio-9p-pci,fsdev=hostroot,mount_tag=hostroot"]
        return _run_guest(argv, work, timeout_s, quiet=quiet, name=f"vm-{accel}",
                          boot_timeout_s=boot_timeout_s)
    finally:
        shutil.rmtree(work, ignore_errors=True)


# ---------------------------------------------------------------------------- dependencies

BASE_PACKAGES = {"can-utils": "candump", "iproute2": "ip"}  # package: a command it brings
UML_PACKAGES = ("user-mode-linux", "kmod")
VM_PACKAGES = ("qemu-system-x86", "linux-image-amd64", "busybox-static", "kmod")


def cpu_outgrows_uml(cpuinfo: str) -> bool:
    """AVX-512 or AMX: an XSAVE area larger than the fixed buffer UML 6.1 hands to
    PTRACE_SETREGSET, which the host refuses (EFAULT), so UML panics before its init."""
    m = re.search(r"^flags\s*:\s*(.*)$", cpuinfo, re.M)
    flags = set(m.group(1).split()) if m else set()
    return bool(flags & {"avx512f", "amx_tile"})


def missing_vm_packages(host: Host) -> list[str]:
    need = []
    if host.which("qemu-system-x86_64") is None:
        need.append("qemu-system-x86")
    if vm_kernel(host) is None:
        need.append("linux-image-amd64")
    if not _is_static_busybox():
        need.append("busybox-static")
    if host.which("modprobe") is None:
        need.append("kmod")
    return need


def ensure_deps(host: Host, cache: VerdictCache | None, install: Callable[[list[str]], bool],
                cpuinfo: str, tell: Callable[[str], None] = say) -> bool:
    """Install (through ``install``) what the first working backend needs and nothing
    more: the base tools, then nothing if native vcan works, else User-Mode Linux if it
    boots here (not even installed on a CPU it cannot boot on), else the VM's packages."""
    base = [p for p, cmd in BASE_PACKAGES.items() if host.which(cmd) is None]
    if base and not install(base):
        return False
    if probe_native(host).ok:
        return True
    uml_installed = host.exists(uml_kernel())
    if cpu_outgrows_uml(cpuinfo) and not uml_installed:
        tell("not installing User-Mode Linux: this CPU has AVX-512/AMX, whose XSAVE area "
             "UML 6.1 cannot handle (it panics at boot)")
    else:
        need = [] if uml_installed and host.which("insmod") else list(UML_PACKAGES)
        if need and not install(need):
            return False
        v = probe_uml(host, cache, PROBE_TIMEOUT_S["uml"])
        if v.ok:
            return True
        tell(f"User-Mode Linux will not be used: {v.why}")
    need = missing_vm_packages(host)
    return not need or install(need)


def apt_install(host: Host, packages: list[str]) -> bool:
    cmd = ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *packages]
    if not host.is_root() or host.which("apt-get") is None:
        say(f"HIL tests need {' '.join(packages)}. Install them: sudo {' '.join(cmd[:2])} "
            f"--no-install-recommends {' '.join(packages)}")
        return False
    say(f"installing {' '.join(packages)}")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    subprocess.run(["apt-get", "update", "-qq"], env=env, check=False)
    return subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, check=False).returncode == 0


# ------------------------------------------------------------------------------------ main


def main(argv: Sequence[str] | None = None, host: Host | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="with-vcan", description="Run CMD with the SocketCAN interfaces vcan0 and vcan1 "
        "up on a real Linux CAN stack: the host's, User-Mode Linux's or a QEMU guest's.")
    p.add_argument("--backend", choices=BACKENDS, help="use this backend only")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help="end a guest after S seconds, all boots together (default "
                        "%(default).0f)")
    p.add_argument("--boot-timeout", type=float, default=DEFAULT_BOOT_TIMEOUT_S, metavar="S",
                   help="a guest that has not started CMD after S seconds is ended and booted "
                        f"again, {BOOT_ATTEMPTS} boots at most (default %(default).0f)")
    p.add_argument("--which", action="store_true",
                   help="print the backend that would be used (native, uml, vm-kvm, vm-tcg) "
                        "and exit")
    p.add_argument("--forget", action="store_true", help="drop the cached probe verdicts")
    p.add_argument("--install-deps", action="store_true",
                   help="install (apt-get, as root) what the first working backend needs, "
                        "and exit; without root print the command")
    p.add_argument("--guest-time-scale", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="-- CMD [ARGS...]")
    a = p.parse_args(argv)
    if a.guest_time_scale:  # in the guest, before CMD: print the scale for its speed
        base = float(os.environ.get("KRANG_HIL_TIME_SCALE", "1"))
        host_s, guest_s = float(os.environ["KRANG_HIL_HOST_PROBE_S"]), speed_probe_s()
        scale = guest_time_scale(guest_s, host_s, base)
        say(f"guest Python {guest_s / host_s:.1f}x slower than the host's: time scale "
            f"{scale:g} (at least {base:g})")
        print(scale)
        return 0
    cmd = a.cmd[1:] if a.cmd[:1] == ["--"] else a.cmd
    if not cmd and not (a.which or a.install_deps):
        p.error("no command given (usage: with-vcan [--backend B] -- CMD...)")
    host = host or Host()
    cache = VerdictCache(default_cache_dir(), host.machine_key())
    if a.forget:
        cache.path.unlink(missing_ok=True)
    if a.install_deps:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
        ok = ensure_deps(host, cache, lambda pk: apt_install(host, pk), cpuinfo)
        return 0 if ok else 1
    choice = select(real_probes(host, cache), a.backend)
    if choice is None:
        say("no backend can run the HIL tests here; install what one of them needs "
            "(scripts/ensure-hil-deps does it as root)")
        return 3
    if a.which:
        print(choice.kind)
        return 0
    os.environ["KRANG_HIL_BACKEND"] = choice.kind
    if "KRANG_HIL_TIME_SCALE" in os.environ:  # the caller's: kept as it is
        scale = f"time scale {os.environ['KRANG_HIL_TIME_SCALE']}"
        os.environ.pop("KRANG_HIL_HOST_PROBE_S", None)
    else:
        os.environ["KRANG_HIL_TIME_SCALE"] = str(TIME_SCALE[choice.kind])
        if choice.backend != "native":  # the guest measures its speed against this
            os.environ["KRANG_HIL_HOST_PROBE_S"] = repr(speed_probe_s())
        scale = f"time scale from its speed, at least {os.environ['KRANG_HIL_TIME_SCALE']}"
    if choice.backend == "native":
        os.execvp(cmd[0], cmd)
    t0 = time.monotonic()
    for attempt in range(1, BOOT_ATTEMPTS + 1):
        left = a.timeout - (time.monotonic() - t0)
        say(f"booting the {choice.kind} guest ({scale}, ended after {left:.0f} s, or after "
            f"{a.boot_timeout:.0f} s if CMD has not started)")
        res = host.boot(choice.backend, cmd, left, quiet=False,
                        accel=choice.verdict.detail.get("accel", "tcg"),
                        boot_timeout_s=a.boot_timeout)
        if not res.boot_hung:
            break
        last = next((ln for ln in reversed(res.tail) if ln.strip()), "no console output")
        say(f"boot {attempt} of the {choice.kind} guest had not started CMD after "
            f"{res.wall_s:.0f} s and was ended (last console line: {last.strip()[:160]})")
    if res.timed_out or res.rc == 125:
        what = ("never started CMD" if res.boot_hung else
                f"hung past {a.timeout:.0f} s and was ended" if res.timed_out else "died")
        say(f"the {choice.kind} guest {what}; its last console lines:")
        for line in res.tail[-15:]:
            print(f"  | {line}", file=sys.stderr)
    say(f"{choice.kind} guest finished in {res.wall_s:.1f} s, exit {res.rc}")
    return res.rc


if __name__ == "__main__":
    sys.exit(main())
