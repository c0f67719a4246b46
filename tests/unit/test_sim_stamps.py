"""The virtual Krang's frames carry the instant their step was due, not the instant its
Python thread got to send them (VirtualKrang._sim_loop); a sim loop behind sends the steps
it owes at once, and one hopelessly behind (MAX_CATCH_UP_S) runs the plant through them
with their frames lost: the stamps and the plant's time stay one clock, as they are for a
robot on a bus, whatever the host does."""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable

import can
import pytest

from krang_hw.app.virtual_krang import MAX_CATCH_UP_S, VirtualKrang
from krang_hw.canopen_codec import SdoUploadData, build_sdo_upload, parse_sdo_response
from krang_hw.driver import to_message
from krang_hw.frame_reader import frame_reader
from krang_hw.frames import Frame
from krang_hw.pair_bus import bus_pair

DMU_IDS = (0x040, 0x050)


def run_with_stall(stall_s: float, run_s: float = 0.6,
                   during_stall: Callable[[can.BusABC], None] | None = None,
                   ) -> tuple[VirtualKrang, list[Frame], list[tuple[float, float]]]:
    """A streaming DMU at 1 kHz on a socket pair; its sim thread held up once for
    ``stall_s`` 0.2 s in (``during_stall``, given the client's end of the pair, runs as
    the hold begins). Returns the Krang, the frames received, (plant t, stamp) of every
    step."""
    a, b = bus_pair("stamps")
    vk = VirtualKrang(a, dmu_streaming=True, owns_bus=True)
    steps: list[tuple[float, float]] = []
    vk.on_step = lambda t, s: steps.append((t, vk.step_stamp or -1.0))
    step, held = vk.step, {"done": False}

    def stalled_step() -> list[Frame]:
        out = step()
        if not held["done"] and vk.t >= 0.2:
            held["done"] = True
            if during_stall is not None:
                during_stall(b)
            time.sleep(stall_s)
        return out

    vk.step = stalled_step  # type: ignore[method-assign]
    read = frame_reader(b)
    frames: list[Frame] = []
    vk.start()
    t_end = time.monotonic() + run_s + stall_s
    try:
        while time.monotonic() < t_end:
            f = read(0.01)
            if isinstance(f, Frame):
                frames.append(f)
    finally:
        vk.stop()
        b.shutdown()
    return vk, frames, steps


@pytest.mark.parametrize("stall_s", [0.02, 0.15, 0.7])
def test_stamps_keep_the_plants_clock_through_a_stall(stall_s: float) -> None:
    vk, frames, steps = run_with_stall(stall_s)
    assert len(steps) > 500
    # one clock: stamp - plant time is the same for every step, the stall's included
    offsets = [stamp - t for t, stamp in steps]
    assert max(offsets) - min(offsets) < 1e-6
    # every frame carries its step's instant: the DMU's every 1 ms to within 1 µs
    dmu = [f.timestamp for f in frames if f.can_id == DMU_IDS[0]]
    gaps = [b - a for a, b in itertools.pairwise(dmu)]
    on_time = [g for g in gaps if g < 1.5e-3]
    assert len(on_time) > 400 and all(abs(g - 1e-3) < 1e-6 for g in on_time)
    t_stall = next(stamp for t, stamp in steps if t >= 0.2)
    around = [b - a for a, b in itertools.pairwise(dmu) if t_stall <= a < t_stall + 0.1]
    if stall_s < MAX_CATCH_UP_S:  # sent late, stamped when due: nothing lost
        assert len(around) >= 99 and max(around) < 1.5e-3
    else:  # hopelessly behind: the missed steps' frames lost, the plant ran on through them
        assert vk.counters["overruns"] >= 1 and vk.counters["frames_lost"] > 100
        assert max(around) > 0.1


def test_a_drives_sdo_answer_is_not_lost_with_the_steps_of_a_hopeless_stall() -> None:
    """Periodic frames of the steps missed in a stall are lost; a drive's answer to an SDO
    request it took before the stall is not (a HIL guest's start-up retries once timed out
    on answers lost that way)."""
    node = 0x20
    req = build_sdo_upload(node, 0x6041, 0)
    vk, frames, _ = run_with_stall(
        MAX_CATCH_UP_S + 0.2, during_stall=lambda b: b.send(to_message(req)))
    assert vk.counters["overruns"] >= 1 and vk.counters["frames_lost"] > 100
    answers = [parse_sdo_response(f) for f in frames if f.can_id == 0x580 + node]
    assert len(answers) == 1 and isinstance(answers[0], SdoUploadData)
    assert (answers[0].index, answers[0].subindex) == (0x6041, 0)
