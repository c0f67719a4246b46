"""The test bed's backend selection (scripts/vcan_bed.py) with faked probes: which backend is
chosen, what is said for each one passed over, what a failing probe costs and that its
verdict is cached, so every machine checks the logic whichever backend it will use."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[2] / "scripts" / "vcan_bed.py"
_spec = importlib.util.spec_from_file_location("vcan_bed", _PATH)
assert _spec is not None and _spec.loader is not None
bed = importlib.util.module_from_spec(_spec)
sys.modules["vcan_bed"] = bed
_spec.loader.exec_module(bed)


class FakeHost(bed.Host):
    """A host whose facts are set by the test; boots are recorded, not run."""

    def __init__(self, *, root: bool = True, ifaces: bool = False, vcan_module: bool = False,
                 uml: bool = True, uml_boots: bool = True, kvm: bool = True,
                 kvm_boots: bool = False, boot_cost_s: float = 0.0) -> None:
        self.root, self.ifaces, self.vcan_module = root, ifaces, vcan_module
        self.uml, self.uml_boots, self.kvm, self.kvm_boots = uml, uml_boots, kvm, kvm_boots
        self.boot_cost_s = boot_cost_s
        self.boots: list[tuple[str, str, tuple[str, ...]]] = []

    def is_root(self) -> bool:
        return self.root

    def which(self, cmd: str) -> str | None:
        return f"/usr/bin/{cmd}"

    def iface_exists(self, name: str) -> bool:
        return self.ifaces

    def run(self, argv: Sequence[str], timeout: float = 30.0) -> int:
        if argv[:3] == ["ip", "link", "add"] and not self.vcan_module:
            return 2
        return 0

    def exists(self, path: str) -> bool:
        return self.uml

    def kvm_usable(self) -> bool:
        return self.kvm

    def machine_key(self) -> str:
        return "fake"

    def boot(self, backend: str, cmd: Sequence[str], timeout_s: float, *, quiet: bool,
             accel: str = "tcg", boot_timeout_s: float | None = None) -> bed.GuestResult:
        self.boots.append((backend, accel, tuple(cmd)))
        ok = self.uml_boots if backend == "uml" else self.kvm_boots
        if ok:
            return bed.GuestResult(0, ["ok"], wall_s=self.boot_cost_s)
        if backend == "uml":
            return bed.GuestResult(125, ["userspace - ptrace set fp regs failed, errno = 14",
                                         "Kernel panic - not syncing: Attempted to kill init!"])
        return bed.GuestResult(124, ["[    0.000000] Linux version 6.1.0"], timed_out=True)


@pytest.fixture(autouse=True)
def vm_ready(monkeypatch: pytest.MonkeyPatch) -> None:
    """The VM's files (kernel with CAN modules, static busybox) are there unless a test says."""
    monkeypatch.setattr(bed, "vm_kernel", lambda host: ("/boot/vmlinuz-6.1.0-x", "6.1.0-x"))
    monkeypatch.setattr(bed, "uml_modules_dir", lambda host: "/usr/lib/uml/modules/6.1/kernel")
    monkeypatch.setattr(bed, "_is_static_busybox", lambda path="/bin/busybox": True)


def choose(host: FakeHost, tmp_path: Path, forced: str | None = None
           ) -> tuple[object, list[str]]:
    said: list[str] = []
    cache = bed.VerdictCache(tmp_path, host.machine_key())
    choice = bed.select(bed.real_probes(host, cache), forced, tell=said.append)
    return choice, said


def test_existing_interfaces_win_without_any_boot(tmp_path: Path) -> None:
    host = FakeHost(ifaces=True)
    choice, said = choose(host, tmp_path)
    assert choice.kind == "native"
    assert said == ["backend native: vcan0, vcan1 already exist"]
    assert host.boots == []


def test_native_vcan_module_is_used_when_root(tmp_path: Path) -> None:
    choice, said = choose(FakeHost(vcan_module=True), tmp_path)
    assert choice.kind == "native"
    assert "created vcan0, vcan1" in said[0]


def test_uml_when_the_kernel_has_no_can_and_uml_boots(tmp_path: Path) -> None:
    host = FakeHost(uml_boots=True)
    choice, said = choose(host, tmp_path)
    assert choice.kind == "uml"
    assert said[0] == ("backend native passed over: this kernel has no vcan module "
                       "(no CAN support)")
    assert said[1].startswith("backend uml: probe boot ran `true`")
    assert host.boots == [("uml", "tcg", ("true",))]


def test_avx512_host_falls_through_to_tcg_saying_why(tmp_path: Path) -> None:
    """The machine of issue 9: UML panics at boot, KVM exists but its guest hangs."""
    host = FakeHost(uml_boots=False, kvm=True, kvm_boots=False)
    choice, said = choose(host, tmp_path)
    assert choice.kind == "vm-tcg"
    assert len(said) == 3
    assert "uml passed over: probe boot failed (exit 125): Kernel panic" in said[1]
    assert "software emulation (TCG; KVM probe failed: probe boot failed (hung for 20 s): " \
           "[    0.000000] Linux version 6.1.0)" in said[2]
    assert [b[:2] for b in host.boots] == [("uml", "tcg"), ("vm", "kvm")]


def test_failed_probes_are_paid_once_per_machine(tmp_path: Path) -> None:
    first = FakeHost(uml_boots=False, kvm_boots=False)
    choose(first, tmp_path)
    assert len(first.boots) == 2
    again = FakeHost(uml_boots=False, kvm_boots=False)
    choice, said = choose(again, tmp_path)
    assert again.boots == []  # both verdicts from the cache: no probe boot at all
    assert choice.kind == "vm-tcg"
    assert said[1].endswith("(cached verdict)")


def test_a_new_machine_key_probes_again(tmp_path: Path) -> None:
    choose(FakeHost(uml_boots=False), tmp_path)

    class OtherMachine(FakeHost):
        def machine_key(self) -> str:
            return "other-cpu"

    host = OtherMachine(uml_boots=True)
    choice, _ = choose(host, tmp_path)
    assert choice.kind == "uml" and len(host.boots) == 1


def test_kvm_used_when_its_probe_boots(tmp_path: Path) -> None:
    host = FakeHost(uml=True, uml_boots=False, kvm=True, kvm_boots=True)
    choice, said = choose(host, tmp_path)
    assert choice.kind == "vm-kvm"
    assert ", KVM (probe boot ran `true`" in said[-1]


def test_no_kvm_device_means_tcg_without_a_probe(tmp_path: Path) -> None:
    host = FakeHost(uml_boots=False, kvm=False)
    choice, said = choose(host, tmp_path)
    assert choice.kind == "vm-tcg"
    assert "/dev/kvm not usable" in said[-1]
    assert [b[0] for b in host.boots] == ["uml"]


def test_forced_backend_is_the_only_one_tried(tmp_path: Path) -> None:
    host = FakeHost(ifaces=True, uml_boots=True)
    choice, said = choose(host, tmp_path, forced="vm")
    assert choice.kind == "vm-tcg" and len(said) == 1


def test_forced_backend_that_cannot_work_is_none(tmp_path: Path) -> None:
    choice, said = choose(FakeHost(root=False), tmp_path, forced="native")
    assert choice is None
    assert said == ["backend native passed over: no vcan0/vcan1 and not root, "
                    "so they cannot be created"]


def test_missing_packages_are_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bed, "_is_static_busybox", lambda path="/bin/busybox": False)
    choice, said = choose(FakeHost(uml=False), tmp_path)
    assert choice is None
    assert "apt-get install user-mode-linux" in said[1]
    assert "apt-get install busybox-static" in said[2]


def test_main_reports_no_backend_with_status_3(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    rc = bed.main(["--backend", "native", "--", "true"], host=FakeHost(root=False))
    assert rc == 3
    assert "no backend can run the HIL tests here" in capsys.readouterr().err


def test_main_which_prints_the_kind(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert bed.main(["--which"], host=FakeHost(uml_boots=False)) == 0
    assert capsys.readouterr().out.strip() == "vm-tcg"


class SuiteBoots(FakeHost):
    """Probe boots as FakeHost's; the suite's boots give RESULTS in turn (the last one
    repeated), and each is recorded with the boot timeout it was given."""

    def __init__(self, results: list[bed.GuestResult], **kw: bool) -> None:
        super().__init__(**kw)
        self.results = results
        self.suite_boots: list[float | None] = []

    def boot(self, backend: str, cmd: Sequence[str], timeout_s: float, *, quiet: bool,
             accel: str = "tcg", boot_timeout_s: float | None = None) -> bed.GuestResult:
        if cmd == ["true"]:
            return super().boot(backend, cmd, timeout_s, quiet=quiet, accel=accel)
        self.suite_boots.append(boot_timeout_s)
        return self.results[min(len(self.suite_boots), len(self.results)) - 1]


def test_hung_guest_is_reported_with_its_console(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    hung = bed.GuestResult(124, ["collected 11 items", "tests/hil/test_x.py ."],
                           timed_out=True, wall_s=60.0)
    host = SuiteBoots([hung], uml_boots=True)
    rc = bed.main(["--timeout", "60", "--", "pytest"], host=host)
    err = capsys.readouterr().err
    assert rc == 124 and len(host.suite_boots) == 1  # hung after CMD started: not booted again
    assert "the uml guest hung past 60 s and was ended; its last console lines:" in err
    assert "  | tests/hil/test_x.py ." in err


def test_guest_hung_at_boot_is_booted_once_more(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    hung = bed.GuestResult(124, [], timed_out=True, wall_s=7.0, boot_hung=True)
    host = SuiteBoots([hung, bed.GuestResult(0, ["1 passed"], wall_s=3.0)], uml_boots=True)
    rc = bed.main(["--boot-timeout", "7", "--", "pytest"], host=host)
    err = capsys.readouterr().err
    assert rc == 0 and host.suite_boots == [7.0, 7.0]
    assert "boot 1 of the uml guest had not started CMD after 7 s and was ended " \
           "(last console line: no console output)" in err


def test_guest_hung_twice_at_boot_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    hung = bed.GuestResult(124, ["[    1.0] Run /init as init process"], timed_out=True,
                           wall_s=5.0, boot_hung=True)
    host = SuiteBoots([hung], uml_boots=True)
    rc = bed.main(["--boot-timeout", "5", "--", "pytest"], host=host)
    err = capsys.readouterr().err
    assert rc == 124 and len(host.suite_boots) == bed.BOOT_ATTEMPTS
    assert "the uml guest never started CMD; its last console lines:" in err
    assert "  | [    1.0] Run /init as init process" in err


def _monitor(tmp_path: Path, script: str) -> list[str]:
    """A stand-in for the guest's monitor process: a shell running SCRIPT in the work dir."""
    (tmp_path / "rc").write_text("125\n")
    return ["sh", "-c", f"cd {tmp_path} && {script}"]


def test_run_guest_ends_a_guest_that_never_starts_cmd(tmp_path: Path) -> None:
    res = bed._run_guest(_monitor(tmp_path, "echo booting; sleep 30"), tmp_path, 60.0,
                         quiet=True, name="t", boot_timeout_s=0.5)
    assert res.boot_hung and res.timed_out and res.rc == 124
    assert res.wall_s < 10.0 and res.tail == ["booting"]


def test_run_guest_lets_a_started_cmd_run_past_the_boot_timeout(tmp_path: Path) -> None:
    script = f": > {bed.STARTED}; sleep 1.5; echo 0 > rc"
    res = bed._run_guest(_monitor(tmp_path, script), tmp_path, 60.0, quiet=True, name="t",
                         boot_timeout_s=0.5)
    assert not res.boot_hung and not res.timed_out and res.rc == 0
    assert res.wall_s >= 1.5


def test_run_guest_ends_a_started_cmd_at_the_timeout(tmp_path: Path) -> None:
    res = bed._run_guest(_monitor(tmp_path, f": > {bed.STARTED}; sleep 30"), tmp_path, 1.0,
                         quiet=True, name="t", boot_timeout_s=0.5)
    assert res.timed_out and not res.boot_hung and res.rc == 124
    assert res.wall_s < 10.0


def test_module_closure_puts_dependencies_first(tmp_path: Path) -> None:
    (tmp_path / "modules.dep").write_text(
        "kernel/fs/9p/9p.ko: kernel/net/9p/9pnet.ko kernel/fs/netfs/netfs.ko\n"
        "kernel/net/9p/9pnet.ko:\n"
        "kernel/fs/netfs/netfs.ko:\n"
        "kernel/net/9p/9pnet_virtio.ko: kernel/net/9p/9pnet.ko kernel/drivers/virtio/virtio.ko\n"
        "kernel/drivers/virtio/virtio.ko:\n")
    order = bed._module_closure(tmp_path, ["9pnet_virtio", "9p"])
    assert order == ["kernel/drivers/virtio/virtio.ko", "kernel/net/9p/9pnet.ko",
                     "kernel/net/9p/9pnet_virtio.ko", "kernel/fs/netfs/netfs.ko",
                     "kernel/fs/9p/9p.ko"]
    with pytest.raises(FileNotFoundError, match="vcan"):
        bed._module_closure(tmp_path, ["vcan"])


def test_cpio_newc_layout() -> None:
    blob = bed._cpio_newc([("init", 0o100755, b"#!/bin/sh\n")])
    assert blob.startswith(b"070701")
    assert len(blob) % 4 == 0
    assert b"init\0" in blob and b"#!/bin/sh\n" in blob and b"TRAILER!!!\0" in blob
    # c_filesize field (7th) of the first entry
    assert int(blob[6 + 6 * 8:6 + 7 * 8], 16) == 10


AVX512 = "flags\t\t: fpu sse2 avx2 avx512f avx512bw amx_tile\n"
PLAIN = "flags\t\t: fpu sse2 avx2\n"


def deps(host: FakeHost, tmp_path: Path, cpuinfo: str) -> tuple[bool, list[list[str]],
                                                              list[str]]:
    installed: list[list[str]] = []
    said: list[str] = []

    def install(pk: list[str]) -> bool:
        installed.append(pk)
        return True

    ok = bed.ensure_deps(host, bed.VerdictCache(tmp_path, "fake"), install, cpuinfo,
                         tell=said.append)
    return ok, installed, said


def test_deps_nothing_more_when_native_vcan_works(tmp_path: Path) -> None:
    ok, installed, _ = deps(FakeHost(vcan_module=True), tmp_path, AVX512)
    assert ok and installed == []


def test_deps_avx512_host_gets_the_vm_only(tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bed, "missing_vm_packages",
                        lambda host: ["qemu-system-x86", "linux-image-amd64", "busybox-static"])
    host = FakeHost(uml=False)
    ok, installed, said = deps(host, tmp_path, AVX512)
    assert ok and installed == [["qemu-system-x86", "linux-image-amd64", "busybox-static"]]
    assert "not installing User-Mode Linux: this CPU has AVX-512/AMX" in said[0]
    assert host.boots == []


def test_deps_uml_host_stops_at_uml(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bed, "missing_vm_packages", lambda host: ["qemu-system-x86"])

    class Fresh(FakeHost):  # UML not installed until install() runs
        def exists(self, path: str) -> bool:
            return bool(installed_now)

    installed_now: list[str] = []
    host = Fresh(uml_boots=True)
    said: list[str] = []

    def install(pk: list[str]) -> bool:
        installed_now.extend(pk)
        return True

    assert bed.ensure_deps(host, bed.VerdictCache(tmp_path, "fake"), install, PLAIN,
                           tell=said.append)
    assert installed_now == list(bed.UML_PACKAGES)  # and not the VM's
    assert [b[0] for b in host.boots] == ["uml"]


def test_deps_uml_that_does_not_boot_falls_to_the_vm(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bed, "missing_vm_packages", lambda host: ["qemu-system-x86"])
    ok, installed, said = deps(FakeHost(uml=True, uml_boots=False), tmp_path, PLAIN)
    assert ok and installed == [["qemu-system-x86"]]
    assert said[0].startswith("User-Mode Linux will not be used: probe boot failed (exit 125)")


def test_deps_without_root_prints_the_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert not bed.apt_install(FakeHost(root=False), ["qemu-system-x86", "busybox-static"])
    err = capsys.readouterr().err
    assert ("sudo apt-get install --no-install-recommends qemu-system-x86 busybox-static"
            in err)


def test_cpu_flags_that_outgrow_uml() -> None:
    assert bed.cpu_outgrows_uml(AVX512)
    assert not bed.cpu_outgrows_uml(PLAIN)
    assert not bed.cpu_outgrows_uml("")


def test_guest_time_scale_follows_the_guests_speed() -> None:
    per = bed.GUEST_SLOWDOWN_PER_SCALE
    assert bed.guest_time_scale(1.0, 1.0, 1.0) == 1.0  # KVM: native speed
    assert bed.guest_time_scale(20 * per, 1.0, 10.0) == 20.0
    assert bed.guest_time_scale(15.2 * per, 1.0, 10.0) == 15.5  # rounded up to 0.5
    assert bed.guest_time_scale(3 * per, 1.0, 10.0) == 10.0  # never below the backend's
    assert bed.guest_time_scale(1e3 * per, 1.0, 10.0) == bed.MAX_TIME_SCALE


def test_main_has_the_guest_measure_its_speed_unless_a_scale_is_given(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    env: dict[str, str] = {"XDG_CACHE_HOME": str(tmp_path)}
    monkeypatch.setattr(bed.os, "environ", env)
    monkeypatch.setattr(bed, "speed_probe_s", lambda repeats=5: 0.014)
    bed.main(["--", "pytest"], host=FakeHost(uml=False))  # the TCG guest (a fake boot)
    assert env["KRANG_HIL_TIME_SCALE"] == str(bed.TIME_SCALE["vm-tcg"])
    assert env["KRANG_HIL_HOST_PROBE_S"] == "0.014"
    env["KRANG_HIL_TIME_SCALE"] = "4"  # the caller's own: no measuring
    bed.main(["--", "pytest"], host=FakeHost(uml=False))
    assert env["KRANG_HIL_TIME_SCALE"] == "4" and "KRANG_HIL_HOST_PROBE_S" not in env


def test_the_guest_prints_its_scale(monkeypatch: pytest.MonkeyPatch,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    env = {"KRANG_HIL_TIME_SCALE": "10.0", "KRANG_HIL_HOST_PROBE_S": "0.01"}
    monkeypatch.setattr(bed.os, "environ", env)
    guest_s = 0.01 * 16 * bed.GUEST_SLOWDOWN_PER_SCALE  # 16 units of scale slower
    monkeypatch.setattr(bed, "speed_probe_s", lambda repeats=5: guest_s)
    assert bed.main(["--guest-time-scale"]) == 0
    out = capsys.readouterr()
    assert float(out.out) == 16.0 and "time scale 16 (at least 10)" in out.err
