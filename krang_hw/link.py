"""The bus link's health as a receive loop sees it: consecutive failures mark the interface
down (``ip link set can0 down``, a cable pulled), the next frame received marks it up again.
Pure bookkeeping: the loops that call the bus (``KrangDriver``'s I/O thread,
``BusListener``) say what happened and sleep as told."""

from __future__ import annotations

__all__ = ["BUS_DOWN_AFTER_ERRORS", "BUS_DOWN_RETRY_S", "LinkHealth"]

BUS_DOWN_AFTER_ERRORS = 5  # consecutive receive (or send) errors: the interface is down
BUS_DOWN_RETRY_S = 0.01  # s: while down, try again this often


class LinkHealth:
    """``counts`` is the owner's counter dict: ``rx_errors``, ``bus_down`` and
    ``bus_recoveries`` are kept in it (and ``tx_errors`` by ``send_failed``)."""

    __slots__ = ("_rx_in_row", "_tx_in_row", "counts", "down", "error")

    def __init__(self, counts: dict[str, int]) -> None:
        self.counts = counts
        for k in ("rx_errors", "bus_down", "bus_recoveries"):
            counts.setdefault(k, 0)
        self.down = False  # the interface stopped working
        self.error: str | None = None  # the last error (kept until a frame comes again)
        self._rx_in_row = 0
        self._tx_in_row = 0

    def received(self, got_frame: bool) -> None:
        """A receive call returned (with a frame or after its timeout)."""
        self._rx_in_row = 0
        if got_frame and self.down:  # frames again: resumed
            self.down = False
            self.error = None
            self.counts["bus_recoveries"] += 1

    def receive_failed(self, exc: BaseException, retry_up_s: float = BUS_DOWN_RETRY_S
                       ) -> float:
        """Returns the s to wait before the next receive: BUS_DOWN_RETRY_S while down,
        ``retry_up_s`` before that."""
        self.counts["rx_errors"] += 1
        self._rx_in_row += 1
        self._mark(self._rx_in_row, f"{type(exc).__name__}: {exc}", always=True)
        return BUS_DOWN_RETRY_S if self.down else retry_up_s

    def sent(self) -> None:
        self._tx_in_row = 0

    def send_failed(self, exc: BaseException) -> None:
        """A SocketCAN interface that is down fails sends (ENETDOWN) while its receive just
        stays silent: the sends are what tell."""
        self.counts["tx_errors"] = self.counts.get("tx_errors", 0) + 1
        self._tx_in_row += 1
        self._mark(self._tx_in_row, f"send: {type(exc).__name__}: {exc}", always=False)

    def _mark(self, in_row: int, error: str, always: bool) -> None:
        if in_row >= BUS_DOWN_AFTER_ERRORS and not self.down:
            self.down = True
            self.counts["bus_down"] += 1
            self.error = error
        elif always:
            self.error = error
