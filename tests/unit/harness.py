"""A pure bus for protocol tests: KrangProtocol and the virtual devices exchange frames on a
simulated clock, with no sockets and no threads."""

from __future__ import annotations

from dataclasses import dataclass, field

from krang_hw.frames import Frame
from krang_hw.protocol import KrangProtocol, ProtocolConfig
from krang_hw.virtual.devices import VirtualDmu, VirtualDrive


@dataclass
class PureBus:
    config: ProtocolConfig = field(default_factory=ProtocolConfig)
    dmu_streaming: bool = False

    def __post_init__(self) -> None:
        self.proto = KrangProtocol(self.config)
        self.left = VirtualDrive(self.config.left_node, sign=1)
        self.right = VirtualDrive(self.config.right_node, sign=-1)
        self.dmu = VirtualDmu(streaming=self.dmu_streaming)
        self.now = 0.0
        self.events: list[object] = []
        self.wire: list[Frame] = []  # every frame the protocol sent, in order

    def send(self, frames: list[Frame]) -> None:
        for f in frames:
            self.wire.append(Frame(f.can_id, f.data, self.now))
            self.left.handle(f, self.now)
            self.right.handle(f, self.now)
            self.dmu.handle(f)

    def step(self, dt: float = 1e-3, imu: bool = True) -> None:
        self.now += dt
        for dev in (self.left, self.right):
            dev.tick(self.now)
        rx = self.left.due(self.now) + self.right.due(self.now)
        if imu:
            rx += self.dmu.tick((0.0, 0.0, 0.0), (1.0, 1.0, 9.0))
        for f in rx:
            ev, out = self.proto.receive(Frame(f.can_id, f.data, self.now), self.now)
            self.events += ev
            self.send(out)
        ev, out = self.proto.poll(self.now)
        self.events += ev
        self.send(out)

    def start(self, max_s: float = 30.0) -> None:
        self.send(self.proto.start(self.now))
        while self.now < max_s and not (self.proto.drives_ready or self.proto.startup_failed):
            self.step()
