"""A CANopen slave on a python-can virtual bus, for the CAN driver tests (a real bus, no mocks).

It answers NMT and expedited SDO downloads from its own thread, and the test drives the rest
(heartbeats, PDOs, boot-up) explicitly, so each test decides exactly what the bus carries.
"""

from __future__ import annotations

import threading
import uuid
from typing import Any

import can
from ehss_rt.drivers import can_bus as cb


def channel_name() -> str:
    return f"ehss-test-{uuid.uuid4().hex[:8]}"


class VirtualNode:
    def __init__(self, channel: str, node_id: int, answer_sdo: bool = True) -> None:
        self.node_id = node_id
        self.channel = channel
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.state = cb.PRE_OPERATIONAL
        self.answer_sdo = answer_sdo
        self.od: dict[tuple[int, int], int] = {}
        self.received: list[tuple[int, bytes]] = []
        self.lock = threading.Lock()
        self.on_sync: Any = None  # called (in the node's thread) for each SYNC
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.01)
            if msg is None:
                continue
            data = bytes(msg.data)
            with self.lock:
                self.received.append((msg.arbitration_id, data))
            if msg.arbitration_id == cb.NMT and len(data) >= 2 and data[1] in (0, self.node_id):
                if data[0] == cb.NMT_START:
                    self.state = cb.OPERATIONAL
            elif msg.arbitration_id == cb.SDO_RX + self.node_id and self.answer_sdo:
                size = 4 - ((data[0] >> 2) & 3)
                self.od[(data[1] | data[2] << 8, data[3])] = int.from_bytes(data[4:4 + size],
                                                                          "little")
                self.send(cb.SDO_TX + self.node_id, bytes([0x60, *data[1:4], 0, 0, 0, 0]))
            elif msg.arbitration_id == cb.SYNC and self.on_sync is not None:
                self.on_sync()

    def send(self, can_id: int, data: bytes | bytearray) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def heartbeat(self, state: int | None = None) -> None:
        self.send(cb.HEARTBEAT + self.node_id, bytes([self.state if state is None else state]))

    def frames(self, can_id: int) -> list[bytes]:
        with self.lock:
            return [d for i, d in self.received if i == can_id]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.bus.shutdown()
