"""A CANopen node and a hostile bus on python-can's virtual interface, from CiA 301 alone.

Nothing here comes from the driver: the COB-IDs, NMT commands and states, the SDO protocol
bytes and the SocketCAN error frame classes are written down from the specifications, and
every frame is a ``can.Message`` built by hand, flags included (error, extended, remote, FD).
"""

from __future__ import annotations

import threading
import uuid
from typing import Any

import can

# CiA 301 predefined connection set
NMT = 0x000
SYNC = 0x080
TPDO1 = 0x180
RPDO1 = 0x200
TPDO2 = 0x280
RPDO2 = 0x300
SDO_TX = 0x580  # server (node) -> client
SDO_RX = 0x600  # client -> server (node)
HEARTBEAT = 0x700

NMT_START = 0x01
BOOTUP = 0x00
STOPPED = 0x04
OPERATIONAL = 0x05
PRE_OPERATIONAL = 0x7F

# SocketCAN error frames (linux/can/error.h): class bits in the id, details in the data
ERR_CRTL = 0x004
ERR_BUSOFF = 0x040
ERR_PROT = 0x008
ERR_RESTARTED = 0x100
ERR_CNT = 0x200
CRTL_RX_WARNING = 0x04
CRTL_TX_PASSIVE = 0x20
CRTL_ACTIVE = 0x40


def channel_name() -> str:
    return f"ehss-peer-{uuid.uuid4().hex[:8]}"


def position_payload(counts: int, size: int = 4, signed: bool = False,
                     byte_order: str = "little", offset: int = 0,
                     dlc: int | None = None) -> bytes:
    data = bytearray(dlc if dlc is not None else offset + size)
    data[offset:offset + size] = counts.to_bytes(size, byte_order, signed=signed)  # type: ignore[arg-type]
    return bytes(data)


class CanPeer:
    """A node on a virtual bus: answers NMT and expedited SDO downloads from its own thread;
    the test sends everything else (heartbeats, PDOs, odd frames) explicitly."""

    def __init__(self, channel: str, node_id: int, answer_sdo: bool = True) -> None:
        self.node_id = node_id
        self.channel = channel
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.state = PRE_OPERATIONAL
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
            cob = msg.arbitration_id
            if cob == NMT and len(data) >= 2 and data[1] in (0, self.node_id):
                if data[0] == NMT_START:
                    self.state = OPERATIONAL
            elif cob == SDO_RX + self.node_id and self.answer_sdo and data:
                # expedited download, size indicated: ccs=1, e=1, s=1, n = 4 - size
                size = 4 - ((data[0] >> 2) & 3)
                index = data[1] | data[2] << 8
                self.od[(index, data[3])] = int.from_bytes(data[4:4 + size], "little")
                self.send(SDO_TX + self.node_id, bytes([0x60, data[1], data[2], data[3],
                                                        0, 0, 0, 0]))
            elif cob == SYNC and self.on_sync is not None:
                self.on_sync()

    def send(self, can_id: int, data: bytes | bytearray) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def heartbeat(self, state: int | None = None) -> None:
        self.send(HEARTBEAT + self.node_id, bytes([self.state if state is None else state]))

    def pdo(self, counts: int, **layout: Any) -> None:
        self.send(TPDO1 + self.node_id, position_payload(counts, **layout))

    # -- frames that are not data ------------------------------------------------------------

    def error_frame(self, err_class: int, data: bytes = bytes(8)) -> None:
        self.bus.send(can.Message(arbitration_id=err_class, is_error_frame=True,
                                  is_extended_id=False, data=data, dlc=8))

    def extended(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, is_extended_id=True, data=data))

    def remote(self, can_id: int, dlc: int = 4) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, is_extended_id=False,
                                  is_remote_frame=True, dlc=dlc))

    def fd(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, is_extended_id=False, is_fd=True,
                                  data=data))

    def frames(self, can_id: int) -> list[bytes]:
        with self.lock:
            return [d for i, d in self.received if i == can_id]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.bus.shutdown()
