"""Shared fixtures. HIL tests (marker ``hil``) need vcan0/vcan1: run them through
``scripts/with-vcan`` (``make test-hil``). Without the interfaces they fail, never skip:
a HIL suite that silently does not run is a defect."""

from __future__ import annotations

import socket

import pytest


def _iface_exists(name: str) -> bool:
    try:
        socket.if_nametoindex(name)
    except OSError:
        return False
    return True


@pytest.fixture
def vcan_channel() -> str:
    """Name of a SocketCAN interface that is up (vcan0)."""
    if not _iface_exists("vcan0"):
        pytest.fail(
            "vcan0 does not exist: HIL tests must run on SocketCAN. "
            "Use `make test-hil` or `scripts/with-vcan -- python -m pytest -m hil`."
        )
    return "vcan0"


@pytest.fixture
def vcan_pair() -> tuple[str, str]:
    """Two separate SocketCAN interfaces (vcan0, vcan1)."""
    for name in ("vcan0", "vcan1"):
        if not _iface_exists(name):
            pytest.fail(f"{name} does not exist: run the HIL tests through scripts/with-vcan")
    return ("vcan0", "vcan1")


@pytest.fixture(scope="session")
def hil_scale() -> float:
    """How much slower than real time the HIL tests run their timing (KRANG_HIL_TIME_SCALE,
    set by scripts/with-vcan: 1 native, in a guest from its measured Python speed, at least
    3 UML and 20 under QEMU's software emulation, where Python runs 14-40x slower). The
    virtual Krang's clock, the driver's
    deadlines and the tests' sleeps and tolerances all stretch by it, so each test checks
    the same timing relation in stretched time instead of racing a slow guest."""
    import os

    raw = os.environ.get("KRANG_HIL_TIME_SCALE", "1")
    try:
        scale = float(raw)
    except ValueError:
        pytest.fail(f"KRANG_HIL_TIME_SCALE={raw!r} is not a number")
    if not scale >= 1.0:
        pytest.fail(f"KRANG_HIL_TIME_SCALE={raw!r} must be >= 1 (1 = real time)")
    return scale
