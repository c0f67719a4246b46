"""``ZenohLink``'s polled commands: they wait in zenoh's ring channels until ``poll`` hands
them to ``on_command`` on the polling thread (the daemon's CAN I/O thread), in order per
key, the newest ``COMMAND_RING`` kept."""

from __future__ import annotations

import random
import threading
import time

from krang_hw.app.zenoh_link import COMMAND_RING, ZenohLink


def _link(got: list[tuple[str, bytes, str]]) -> ZenohLink:
    table = {"prefix": f"ktest{random.randrange(1 << 30)}", "mode": "peer",
             "multicast_scouting": False}
    return ZenohLink(table, lambda n, p: got.append((n, p, threading.current_thread().name)),
                     poll_commands=True)


def _wait_delivered(link: ZenohLink, got: list, n: int) -> None:
    deadline = time.monotonic() + 5.0
    while len(got) < n and time.monotonic() < deadline:
        time.sleep(0.05)
        link.poll()


def test_commands_wait_for_poll_and_come_in_order_on_the_polling_thread() -> None:
    got: list[tuple[str, bytes, str]] = []
    link = _link(got)
    try:
        for k in range(3):
            link.session.put(f"{link.prefix}/cmd/torque", str(k).encode())
        link.session.put(f"{link.prefix}/cmd/reset", b"{}")
        time.sleep(0.3)
        assert got == []  # nothing until polled: no zenoh thread runs our Python
        _wait_delivered(link, got, 4)
        torque = [p for n, p, _ in got if n == "cmd/torque"]
        assert torque == [b"0", b"1", b"2"]
        assert ("cmd/reset", b"{}") in [(n, p) for n, p, _ in got]
        assert {th for _, _, th in got} == {threading.current_thread().name}
    finally:
        link.close()


def test_between_two_polls_the_newest_commands_are_kept() -> None:
    got: list[tuple[str, bytes, str]] = []
    link = _link(got)
    try:
        n = COMMAND_RING + 10
        for k in range(n):
            link.session.put(f"{link.prefix}/cmd/torque", str(k).encode())
        time.sleep(0.5)
        link.poll()
        assert [int(p) for _, p, _ in got] == list(range(10, n))
    finally:
        link.close()
