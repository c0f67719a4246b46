"""LinkHealth: the up/down bookkeeping both receive loops share."""

from krang_hw.link import BUS_DOWN_AFTER_ERRORS, BUS_DOWN_RETRY_S, LinkHealth


def test_down_after_consecutive_receive_errors_and_up_on_the_next_frame() -> None:
    counts: dict[str, int] = {}
    link = LinkHealth(counts)
    for _ in range(BUS_DOWN_AFTER_ERRORS - 1):
        assert link.receive_failed(OSError("ENETDOWN"), 0.002) == 0.002
    assert not link.down and link.error == "OSError: ENETDOWN"
    link.received(False)  # a timeout in between resets the streak
    for _ in range(BUS_DOWN_AFTER_ERRORS):
        wait = link.receive_failed(OSError("ENETDOWN"), 0.002)
    assert link.down and wait == BUS_DOWN_RETRY_S
    assert counts == {"rx_errors": 2 * BUS_DOWN_AFTER_ERRORS - 1, "bus_down": 1,
                      "bus_recoveries": 0}
    link.received(False)  # a receive that timed out says nothing about the link
    assert link.down
    link.received(True)
    assert not link.down and link.error is None and counts["bus_recoveries"] == 1


def test_sends_alone_tell_a_silent_interface_is_down() -> None:
    counts: dict[str, int] = {"tx_errors": 0}
    link = LinkHealth(counts)
    for _ in range(BUS_DOWN_AFTER_ERRORS):
        link.send_failed(OSError("No buffer space available"))
    assert link.down and link.error == "send: OSError: No buffer space available"
    assert counts["tx_errors"] == BUS_DOWN_AFTER_ERRORS and counts["bus_down"] == 1
    link.sent()
    link.send_failed(OSError("again"))
    assert counts["bus_down"] == 1  # one outage is counted once
