"""Real-time scheduling for a thread that must not wait for a CPU (Linux): the CAN I/O
thread of the daemon, the virtual Krang's loops standing in for hardware."""

from __future__ import annotations

import os

__all__ = ["fifo_this_thread"]


def fifo_this_thread(priority: int) -> str:
    """Run the calling thread SCHED_FIFO at ``priority`` (1-99; needs root or
    CAP_SYS_NICE). Returns what it got, in words: "off" (priority 0), "SCHED_FIFO <p>", or
    "normal: ..." saying why not and what to do. Never raises."""
    if priority <= 0:
        return "off"
    try:  # pid 0: this thread (Linux schedules threads, not processes)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return (f"normal: SCHED_FIFO {priority} refused ({exc}); run as root, give the "
                "binary CAP_SYS_NICE, or set rt_priority 0")
    return f"SCHED_FIFO {priority}"
