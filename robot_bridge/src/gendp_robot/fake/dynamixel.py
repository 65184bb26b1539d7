"""A fake Dynamixel chain behind a real ``dynamixel_sdk.PortHandler``.

The boundary is the serial line: :class:`FakePortHandler` replaces only the pyserial
object, so the SDK's ``PacketHandler``, ``GroupSyncRead`` and ``GroupSyncWrite`` build,
CRC and parse the real Protocol 2.0 bytes. Each :class:`SimulatedServo` keeps an X-series
control table and moves toward its goal with first-order, rate-limited dynamics while its
torque is on; with torque off it holds still (or sags at ``fall_rad_s`` toward
``rest_ticks``, like a shoulder under gravity) unless a "hand" moves it (a leader arm).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import dynamixel_sdk as dxl

from gendp_robot.arms import control_table as ct

INST_PING, INST_READ, INST_WRITE, INST_REBOOT = 0x01, 0x02, 0x03, 0x08
INST_SYNC_READ, INST_SYNC_WRITE = 0x82, 0x83
ERR_ACCESS, ERR_INSTRUCTION, ERR_DATA_LENGTH = 7, 2, 5
_CRC = dxl.Protocol2PacketHandler().updateCRC


class SimulatedServo:
    """One X-series servo: control table bytes plus simulated motion.

    ``tau_s``: first-order time constant toward the goal; ``max_speed_rad_s``: rate limit.
    ``hand``: optional function of time (s) -> ticks, moving the horn while torque is off.
    """

    def __init__(
        self,
        servo_id: int,
        model: int = 1020,
        position_ticks: float = ct.CENTER_TICKS,
        tau_s: float = 0.03,
        max_speed_rad_s: float = 6.0,
        fall_rad_s: float = 0.0,
        rest_ticks: float = ct.CENTER_TICKS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.id = servo_id
        self.table = bytearray(256)
        self._set(ct.MODEL_NUMBER, model)
        self._set(ct.ID, servo_id)
        self._set(ct.OPERATING_MODE, ct.MODE_POSITION)
        self._set(ct.CURRENT_LIMIT, 1193)
        self._set(ct.MAX_POSITION_LIMIT, ct.TICKS_PER_REV - 1)
        self._set(ct.MIN_POSITION_LIMIT, 0)
        self._set(ct.POSITION_P_GAIN, 800)
        self._set(ct.PRESENT_INPUT_VOLTAGE, 120)
        self._set(ct.PRESENT_TEMPERATURE, 35)
        self.position = float(position_ticks)
        self.velocity = 0.0
        self.tau_s = tau_s
        self.max_speed_ticks = max_speed_rad_s / ct.RAD_PER_TICK
        self.fall_ticks = fall_rad_s / ct.RAD_PER_TICK
        self.rest_ticks = rest_ticks
        self.hand: Callable[[float], float] | None = None
        self.clock = clock
        self._t = clock()
        self._sync_present()
        self._set(ct.GOAL_POSITION, round(self.position))

    def _get(self, reg: ct.Register) -> int:
        raw = int.from_bytes(self.table[reg.address : reg.address + reg.size], "little")
        return ct.to_signed(raw, reg.size) if reg.signed else raw

    def _set(self, reg: ct.Register, value: int) -> None:
        raw = ct.to_unsigned(value, reg.size)
        self.table[reg.address : reg.address + reg.size] = raw.to_bytes(reg.size, "little")

    @property
    def torque(self) -> bool:
        return bool(self.table[ct.TORQUE_ENABLE.address])

    @property
    def goal(self) -> int:
        return self._get(ct.GOAL_POSITION)

    def advance(self) -> None:
        """Integrate the motion up to now."""
        now = self.clock()
        dt = max(now - self._t, 0.0)
        self._t = now
        before = self.position
        lo, hi = self._get(ct.MIN_POSITION_LIMIT), self._get(ct.MAX_POSITION_LIMIT)
        if self.torque and self._get(ct.OPERATING_MODE) in (
            ct.MODE_POSITION,
            ct.MODE_CURRENT_BASED_POSITION,
            ct.MODE_EXTENDED_POSITION,
        ):
            goal = min(max(self.goal, lo), hi)
            step = (goal - self.position) * (1.0 - math.exp(-dt / self.tau_s))
            cap = self.max_speed_ticks * dt
            self.position += max(-cap, min(cap, step))
        elif self.hand is not None:
            self.position = float(self.hand(now))
        elif self.fall_ticks > 0:
            gap = self.rest_ticks - self.position
            self.position += math.copysign(min(abs(gap), self.fall_ticks * dt), gap)
        self.velocity = (self.position - before) / dt if dt > 0 else 0.0
        self._sync_present()

    def _sync_present(self) -> None:
        self._set(ct.PRESENT_POSITION, round(self.position))
        self._set(
            ct.PRESENT_VELOCITY, round(self.velocity * ct.RAD_PER_TICK * 60 / (2 * math.pi) / 0.229)
        )
        self._set(
            ct.PRESENT_CURRENT, round(0.05 * (self.goal - self.position)) if self.torque else 0
        )

    def read(self, address: int, length: int) -> bytes:
        self.advance()
        return bytes(self.table[address : address + length])

    def write(self, address: int, data: bytes) -> int:
        """Returns the status error byte (0 = ok)."""
        self.advance()
        if address + len(data) > len(self.table):
            return ERR_DATA_LENGTH
        if address < ct.EEPROM_END and self.torque:
            return ERR_ACCESS  # EEPROM is locked while torque is on
        self.table[address : address + len(data)] = data
        if address <= ct.TORQUE_ENABLE.address < address + len(data) and self.torque:
            self.velocity = 0.0
        return 0


def _stuff(body: bytes) -> bytes:
    """Protocol 2.0 byte stuffing: FF FF FD -> FF FF FD FD."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def _unstuff(body: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if body[i] == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF:
            if i + 1 < len(body) and body[i + 1] == 0xFD:
                i += 1
        i += 1
    return bytes(out)


def status_packet(servo_id: int, error: int, params: bytes = b"") -> bytes:
    body = _stuff(bytes([0x55, error]) + params)
    n = len(body) + 2
    head = bytes([0xFF, 0xFF, 0xFD, 0x00, servo_id, n & 0xFF, n >> 8])
    crc = _CRC(0, list(head + body), len(head) + len(body))
    return head + body + bytes([crc & 0xFF, crc >> 8])


class FakeChain:
    """The servos on one fake port, answering instruction packets with status packets."""

    def __init__(self, servos: list[SimulatedServo], transfer_s_per_byte: float = 0.0) -> None:
        self.servos = {s.id: s for s in servos}
        self.transfer_s_per_byte = transfer_s_per_byte
        self.lock = threading.Lock()
        self.packets = 0
        self.drop_replies = 0  # fault injection: stay silent for this many packets

    def handle(self, packet: bytes) -> bytes:
        """One instruction packet -> the bytes the chain sends back."""
        if len(packet) < 10 or packet[:4] != b"\xff\xff\xfd\x00":
            return b""
        n = packet[5] | packet[6] << 8
        if len(packet) != 7 + n:
            return b""
        crc = packet[-2] | packet[-1] << 8
        if _CRC(0, list(packet[:-2]), len(packet) - 2) != crc:
            return b""  # a servo ignores a corrupt packet
        sid, inst = packet[4], packet[7]
        params = _unstuff(packet[8:-2])
        with self.lock:
            self.packets += 1
            reply = self._dispatch(sid, inst, params)
            if self.drop_replies > 0 and reply:
                self.drop_replies -= 1
                reply = b""  # e.g. a loose cable: the SDK times out
        if self.transfer_s_per_byte:
            time.sleep(self.transfer_s_per_byte * (len(packet) + len(reply)))
        return reply

    def _dispatch(self, sid: int, inst: int, p: bytes) -> bytes:
        if inst == INST_SYNC_READ:
            addr, length = p[0] | p[1] << 8, p[2] | p[3] << 8
            return b"".join(
                status_packet(i, 0, self.servos[i].read(addr, length))
                for i in p[4:]
                if i in self.servos
            )
        if inst == INST_SYNC_WRITE:
            addr, length = p[0] | p[1] << 8, p[2] | p[3] << 8
            for k in range(4, len(p), length + 1):
                servo = self.servos.get(p[k])
                if servo is not None:
                    servo.write(addr, p[k + 1 : k + 1 + length])
            return b""
        servo = self.servos.get(sid)
        if servo is None:
            return b""  # nobody answers: the SDK times out
        if inst == INST_PING:
            return status_packet(sid, 0, servo.read(0, 2) + bytes([52]))
        if inst == INST_READ:
            addr, length = p[0] | p[1] << 8, p[2] | p[3] << 8
            return status_packet(sid, 0, servo.read(addr, length))
        if inst == INST_WRITE:
            return status_packet(sid, servo.write(p[0] | p[1] << 8, p[2:]))
        if inst == INST_REBOOT:
            servo.table[ct.TORQUE_ENABLE.address] = 0
            return status_packet(sid, 0)
        return status_packet(sid, ERR_INSTRUCTION)


class _FakeSerial:
    """The part of ``serial.Serial`` that ``PortHandler`` uses."""

    def __init__(self, chain: FakeChain) -> None:
        self.chain = chain
        self._rx = bytearray()

    @property
    def in_waiting(self) -> int:
        return len(self._rx)

    def reset_input_buffer(self) -> None:
        self._rx.clear()

    def write(self, data: list[int] | bytes) -> int:
        data = bytes(data)
        self._rx += self.chain.handle(data)
        return len(data)

    def read(self, length: int) -> bytes:
        out = bytes(self._rx[:length])
        del self._rx[:length]
        return out

    def close(self) -> None:
        pass


class FakePortHandler(dxl.PortHandler):
    """A real ``PortHandler`` whose serial device is a :class:`FakeChain`."""

    def __init__(self, port_name: str, chain: FakeChain) -> None:
        super().__init__(port_name)
        self.chain = chain

    def setupPort(self, cflag_baud: int) -> bool:  # noqa: N802 (SDK name)
        self.ser = _FakeSerial(self.chain)
        self.is_open = True
        self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
        return True


class FakeDynamixelNetwork:
    """Fake chains by port name; ``port_factory`` plugs into :class:`DynamixelBus`."""

    def __init__(self) -> None:
        self.chains: dict[str, FakeChain] = {}

    def add_chain(self, port: str, servos: list[SimulatedServo], **kw: float) -> FakeChain:
        self.chains[port] = FakeChain(servos, **kw)
        return self.chains[port]

    def port_factory(self, port: str) -> dxl.PortHandler:
        if port not in self.chains:
            raise KeyError(f"no fake Dynamixel chain on port {port!r} (have {list(self.chains)})")
        return FakePortHandler(port, self.chains[port])


_SLEEP_RAD = (0.0, -1.85, 1.55, 0.0, 0.8, 0.0, 0.0)
"""Interbotix sleep pose (where an unpowered ViperX comes to rest)."""


def vx300s_chain(
    ids: tuple[int, ...], initial_ticks: list[float] | None = None, leader: bool = False
) -> list[SimulatedServo]:
    """Seven simulated servos of a ViperX (XM540 shoulder/elbow) or WidowX leader (XM430/XL430).

    Puppet shoulder and elbow sag when torque is off; leaders hold wherever the hand leaves them.
    """
    initial_ticks = initial_ticks or [ct.CENTER_TICKS] * 7
    models = [1060] * 7 if leader else [1020, 1120, 1120, 1020, 1020, 1020, 1020]
    servos = []
    for k, (i, q) in enumerate(zip(ids, initial_ticks)):
        sag = 0.3 if (not leader and k in (1, 2)) else 0.0
        rest = float(ct.rad_to_ticks(_SLEEP_RAD[k]))
        servos.append(
            SimulatedServo(i, model=models[k], position_ticks=q, fall_rad_s=sag, rest_ticks=rest)
        )
    return servos
