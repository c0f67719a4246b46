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
