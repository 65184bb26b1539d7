"""A thread-safe Dynamixel Protocol 2.0 bus on one serial port (dynamixel-sdk underneath).

Reads and writes of several servos use GroupSyncRead / GroupSyncWrite, one packet per
control step. The port handler is injectable: ``port_factory`` makes the
``dynamixel_sdk.PortHandler`` (the default, a real serial port) or a fake that speaks the
same bytes (:mod:`gendp_robot.fake.dynamixel`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable

import dynamixel_sdk as dxl

from gendp_robot.arms.control_table import (
    MODEL_NUMBER,
    STATUS_ALERT,
    Register,
    to_signed,
    to_unsigned,
)

PortFactory = Callable[[str], dxl.PortHandler]


class DynamixelError(RuntimeError):
    """A failed transfer, naming the port, servo and register."""


class DynamixelBus:
    """One serial port with a chain of servos."""

    def __init__(
        self, port: str, baudrate: int = 1_000_000, port_factory: PortFactory = dxl.PortHandler
    ) -> None:
        self.port_name = port
        self.baudrate = baudrate
        self._port = port_factory(port)
        self._packet = dxl.PacketHandler(2.0)
        self._lock = threading.Lock()
        self._open = False

    def open(self) -> None:
        if not self._port.openPort():
            raise DynamixelError(f"{self.port_name}: cannot open the port")
        if not self._port.setBaudRate(self.baudrate):
            raise DynamixelError(f"{self.port_name}: cannot set baud rate {self.baudrate}")
        self._open = True

    def close(self) -> None:
        if self._open:
            self._port.closePort()
            self._open = False

    def _check(self, what: str, result: int, error: int = 0) -> None:
        if result != dxl.COMM_SUCCESS:
            raise DynamixelError(f"{self.port_name}: {what}: {self._packet.getTxRxResult(result)}")
        # The alert bit only says a hardware error is latched (read address 70); the data
        # of the reply is valid, so it is not a failed transfer.
        if error & ~STATUS_ALERT:
            raise DynamixelError(
                f"{self.port_name}: {what}: {self._packet.getRxPacketError(error)}"
            )

    def ping(self, servo_id: int) -> int:
        """The servo's model number."""
        with self._lock:
            model, result, error = self._packet.ping(self._port, servo_id)
        self._check(f"ping id {servo_id}", result, error)
        return int(model)

    def read(self, servo_id: int, reg: Register) -> int:
        with self._lock:
            fn = {1: self._packet.read1ByteTxRx, 2: self._packet.read2ByteTxRx}.get(
                reg.size, self._packet.read4ByteTxRx
            )
            value, result, error = fn(self._port, servo_id, reg.address)
        self._check(f"read id {servo_id} address {reg.address}", result, error)
        return to_signed(value, reg.size) if reg.signed else int(value)

    def write(self, servo_id: int, reg: Register, value: int) -> None:
        raw = to_unsigned(value, reg.size)
        with self._lock:
            fn = {1: self._packet.write1ByteTxRx, 2: self._packet.write2ByteTxRx}.get(
                reg.size, self._packet.write4ByteTxRx
            )
            result, error = fn(self._port, servo_id, reg.address, raw)
        self._check(f"write id {servo_id} address {reg.address} = {value}", result, error)

    def sync_read(self, reg: Register, ids: Iterable[int]) -> dict[int, int]:
        """One GroupSyncRead of ``reg`` from every id."""
        ids = list(ids)
        with self._lock:
            group = dxl.GroupSyncRead(self._port, self._packet, reg.address, reg.size)
            for i in ids:
                group.addParam(i)
            result = group.txRxPacket()
            self._check(f"sync read address {reg.address} ids {ids}", result)
            out = {}
            for i in ids:
                if not group.isAvailable(i, reg.address, reg.size):
                    raise DynamixelError(
                        f"{self.port_name}: sync read address {reg.address}: no data from id {i}"
                    )
                raw = group.getData(i, reg.address, reg.size)
                out[i] = to_signed(raw, reg.size) if reg.signed else int(raw)
        return out

    def sync_write(self, reg: Register, values: dict[int, int]) -> None:
        """One GroupSyncWrite of ``reg`` to every id (no status packets)."""
        with self._lock:
            group = dxl.GroupSyncWrite(self._port, self._packet, reg.address, reg.size)
            for i, v in values.items():
                raw = to_unsigned(v, reg.size)
                group.addParam(i, list(raw.to_bytes(reg.size, "little")))
            result = group.txPacket()
        self._check(f"sync write address {reg.address} ids {list(values)}", result)

    def reboot(self, servo_id: int) -> None:
        """Reboot one servo: clears a latched hardware error; torque comes back off."""
        with self._lock:
            result, error = self._packet.reboot(self._port, servo_id)
        self._check(f"reboot id {servo_id}", result, error)

    def models(self, ids: Iterable[int]) -> dict[int, int]:
        return {i: self.read(i, MODEL_NUMBER) for i in ids}
