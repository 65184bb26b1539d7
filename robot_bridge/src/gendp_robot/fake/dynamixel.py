"""A fake Dynamixel chain behind a real ``dynamixel_sdk.PortHandler``.

The boundary is the serial line: :class:`FakePortHandler` replaces only the pyserial
object, so the SDK's ``PacketHandler``, ``GroupSyncRead`` and ``GroupSyncWrite`` build,
CRC and parse the real Protocol 2.0 bytes. Each :class:`SimulatedServo` keeps an X-series
control table and moves toward its goal with first-order, rate-limited dynamics while its
torque is on; with torque off it holds still (or sags at ``fall_rad_s`` toward
``rest_ticks``, like a shoulder under gravity) unless a "hand" moves it (a leader arm).

What the servos model beyond that, so set-up code has something to get wrong:

- Drive Mode (address 10): bit 0 reverses the direction. ``position`` is the joint in the
  frame of the drive mode the servo is mounted for (``mount_drive_mode``); another bit 0
  mirrors goal and present position about the centre. Bit 2 selects a time-based profile:
  Profile Velocity is then the time (ms) a move takes (a leftover 2000 makes the arm lag).
  Homing Offset (address 20) is added to the reported position.
- Shadow servos (a second motor on the shoulder / elbow): a servo whose Secondary ID is
  set takes the packets addressed to that id without replying; mechanically it turns
  with its primary. Both torqued with goals apart (a shadow left on its own id) fight:
  after ``overload_s`` both latch an overload.
- Hardware Error Status (address 70): an overload (position mode, goal far from reach for
  ``overload_s``, e.g. against an obstacle) or an injected error latches, torque goes off
  and will not come back on until a reboot; every status packet carries the alert bit.
  In current-based position mode the current is capped, so a gripper squeezing does not
  overload.
- The line: every packet costs ``10 / baudrate`` s per byte each way; a reply waits the
  FTDI latency timer (``latency_timer_ms``, 16 by default on Linux, 1 after ALOHA's udev
  rule) because the adapter holds short replies in its buffer until the timer fires.
  Replies can be dropped (``drop_replies`` in a row, or ``drop_probability`` each).
"""

from __future__ import annotations

import math
import random
import threading
from collections.abc import Callable

import dynamixel_sdk as dxl

from gendp_robot import clock
from gendp_robot.arms import control_table as ct

INST_PING, INST_READ, INST_WRITE, INST_REBOOT = 0x01, 0x02, 0x03, 0x08
INST_SYNC_READ, INST_SYNC_WRITE = 0x82, 0x83
ERR_ACCESS, ERR_INSTRUCTION, ERR_DATA_LENGTH = 7, 2, 5
_CRC = dxl.Protocol2PacketHandler().updateCRC
_POSITION_MODES = (
    ct.MODE_POSITION,
    ct.MODE_CURRENT_BASED_POSITION,
    ct.MODE_EXTENDED_POSITION,
)


class SimulatedServo:
    """One X-series servo: control table bytes plus simulated motion.

    ``tau_s``: first-order time constant toward the goal; ``max_speed_rad_s``: rate limit.
    ``hand``: optional function of time (s) -> ticks, moving the horn while torque is off.
    ``obstacle``: optional (lo, hi) ticks the horn cannot leave (something in the way).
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
        clock: Callable[[], float] = clock.monotonic,
        mount_drive_mode: int = 0,
        overload_s: float = 1.0,
        overload_error_ticks: float = 150.0,
    ) -> None:
        self.id = servo_id
        self.table = bytearray(256)
        self._set(ct.MODEL_NUMBER, model)
        self._set(ct.ID, servo_id)
        self._set(ct.DRIVE_MODE, mount_drive_mode)
        self._set(ct.SECONDARY_ID, ct.SECONDARY_ID_NONE)
        self._set(ct.OPERATING_MODE, ct.MODE_POSITION)
        self._set(ct.CURRENT_LIMIT, 1193)
        self._set(ct.MAX_POSITION_LIMIT, ct.TICKS_PER_REV - 1)
        self._set(ct.MIN_POSITION_LIMIT, 0)
        self._set(ct.POSITION_P_GAIN, 800)
        self._set(ct.PRESENT_INPUT_VOLTAGE, 120)
        self._set(ct.PRESENT_TEMPERATURE, 35)
        self.mount_reverse = mount_drive_mode & ct.DRIVE_MODE_REVERSE
        self.position = float(position_ticks)
        self.velocity = 0.0
        self.tau_s = tau_s
        self.max_speed_ticks = max_speed_rad_s / ct.RAD_PER_TICK
        self.fall_ticks = fall_rad_s / ct.RAD_PER_TICK
        self.rest_ticks = rest_ticks
        self.hand: Callable[[float], float] | None = None
        self.obstacle: tuple[float, float] | None = None
        self.primary: SimulatedServo | None = None  # set on a shadow: turns with it
        self.overload_s = overload_s
        self.overload_error_ticks = overload_error_ticks
        self._strain_s = 0.0
        self._fight_s = 0.0
        self._move_from = self.position
        self.reboots = 0
        self.clock = clock
        self._t = clock()
        self._sync_present()
        self._set(ct.GOAL_POSITION, round(self._report(self.position)))

    def _get(self, reg: ct.Register) -> int:
        raw = int.from_bytes(self.table[reg.address : reg.address + reg.size], "little")
        return ct.to_signed(raw, reg.size) if reg.signed else raw

    def _set(self, reg: ct.Register, value: int) -> None:
        raw = ct.to_unsigned(value, reg.size)
        self.table[reg.address : reg.address + reg.size] = raw.to_bytes(reg.size, "little")

    # ------------------------------------------------------------- frames
    def _mirrored(self) -> bool:
        return (self._get(ct.DRIVE_MODE) & ct.DRIVE_MODE_REVERSE) != self.mount_reverse

    def _report(self, internal: float) -> float:
        """Internal joint ticks -> what the servo reports under its drive mode / homing."""
        x = 2 * ct.CENTER_TICKS - internal if self._mirrored() else internal
        return x + self._get(ct.HOMING_OFFSET)

    def _internal(self, reported: float) -> float:
        x = reported - self._get(ct.HOMING_OFFSET)
        return 2 * ct.CENTER_TICKS - x if self._mirrored() else x

    @property
    def torque(self) -> bool:
        return bool(self.table[ct.TORQUE_ENABLE.address])

    @property
    def hardware_error(self) -> int:
        return self.table[ct.HARDWARE_ERROR_STATUS.address]

    @property
    def goal(self) -> float:
        """The goal in internal joint ticks."""
        return self._internal(self._get(ct.GOAL_POSITION))

    def latch_error(self, bits: int) -> None:
        """A hardware error: latched in address 70, torque off until a reboot."""
        self.table[ct.HARDWARE_ERROR_STATUS.address] |= bits
        self.table[ct.TORQUE_ENABLE.address] = 0

    def reboot(self) -> None:
        self.table[ct.HARDWARE_ERROR_STATUS.address] = 0
        self.table[ct.TORQUE_ENABLE.address] = 0
        self._strain_s = self._fight_s = 0.0
        self.reboots += 1

    def _speed_cap_ticks(self) -> float:
        pv = self._get(ct.PROFILE_VELOCITY)
        if pv <= 0:
            return self.max_speed_ticks
        if self._get(ct.DRIVE_MODE) & ct.DRIVE_MODE_TIME_BASED_PROFILE:
            # time-based: the whole move from where the goal was set takes pv ms
            distance = abs(self.goal - self._move_from)
            return min(self.max_speed_ticks, max(distance, 1.0) / (pv * 1e-3))
        return min(self.max_speed_ticks, pv * 0.229 / 60.0 * ct.TICKS_PER_REV)

    def advance(self) -> None:
        """Integrate the motion up to now."""
        now = self.clock()
        dt = max(now - self._t, 0.0)
        self._t = now
        before = self.position
        lo, hi = self._get(ct.MIN_POSITION_LIMIT), self._get(ct.MAX_POSITION_LIMIT)
        mode = self._get(ct.OPERATING_MODE)
        if self.primary is not None:
            self.position = self.primary.position  # one shaft
        elif self.torque and mode in _POSITION_MODES:
            goal = self._internal(min(max(self._get(ct.GOAL_POSITION), lo), hi))
            step = (goal - self.position) * (1.0 - math.exp(-dt / self.tau_s))
            cap = self._speed_cap_ticks() * dt
            self.position += max(-cap, min(cap, step))
        elif self.hand is not None:
            self.position = float(self.hand(now))
        elif self.fall_ticks > 0:
            gap = self.rest_ticks - self.position
            self.position += math.copysign(min(abs(gap), self.fall_ticks * dt), gap)
        if self.obstacle is not None:
            self.position = min(max(self.position, self.obstacle[0]), self.obstacle[1])
        if self.primary is None and self.torque and mode in _POSITION_MODES:
            strained = abs(self.goal - self.position) > self.overload_error_ticks
            capped = mode == ct.MODE_CURRENT_BASED_POSITION  # current capped by Goal Current
            self._strain_s = self._strain_s + dt if strained and not capped else 0.0
            if self._strain_s >= self.overload_s:
                self.latch_error(0x20)
        self.velocity = (self.position - before) / dt if dt > 0 else 0.0
        self._sync_present()

    def strain(self, dt: float, fighting: bool) -> None:
        """A shadow and its primary pulling against each other (called by the chain)."""
        self._fight_s = self._fight_s + dt if fighting else 0.0
        if self._fight_s >= self.overload_s:
            self.latch_error(0x20)

    def _sync_present(self) -> None:
        self._set(ct.PRESENT_POSITION, round(self._report(self.position)))
        self._set(
            ct.PRESENT_VELOCITY, round(self.velocity * ct.RAD_PER_TICK * 60 / (2 * math.pi) / 0.229)
        )
        current = round(0.05 * (self.goal - self.position)) if self.torque else 0
        if self._get(ct.OPERATING_MODE) == ct.MODE_CURRENT_BASED_POSITION:
            cap = self._get(ct.GOAL_CURRENT)
            current = max(-cap, min(cap, current))
        self._set(ct.PRESENT_CURRENT, current)

    @property
    def status_error(self) -> int:
        return ct.STATUS_ALERT if self.hardware_error else 0

    def read(self, address: int, length: int) -> bytes:
        self.advance()
        return bytes(self.table[address : address + length])

    def write(self, address: int, data: bytes) -> int:
        """Returns the status error byte (0 = ok)."""
        self.advance()
        if address + len(data) > len(self.table):
            return ERR_DATA_LENGTH
        if address < ct.EEPROM_END and self.torque:
            return ERR_ACCESS | self.status_error  # EEPROM is locked while torque is on
        torque_addr = ct.TORQUE_ENABLE.address
        if address <= torque_addr < address + len(data) and self.hardware_error:
            data = bytearray(data)
            data[torque_addr - address] = 0  # a latched error keeps torque off
        goal_addr = ct.GOAL_POSITION.address
        if address <= goal_addr < address + len(data):
            self._move_from = self.position
        self.table[address : address + len(data)] = data
        if address <= torque_addr < address + len(data) and self.torque:
            self.velocity = 0.0
        return self.status_error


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
    """The servos on one fake port, answering instruction packets with status packets.

    ``latency_timer_ms``: the FTDI adapter's latency timer (see the module docstring);
    ``transfer_s_per_byte``: None = 10 bits per byte at the port's baud rate.
    """

    def __init__(
        self,
        servos: list[SimulatedServo],
        transfer_s_per_byte: float | None = None,
        latency_timer_ms: float = 1.0,
        drop_probability: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.servos = {s.id: s for s in servos}
        self.transfer_s_per_byte = transfer_s_per_byte
        self.baudrate = 1_000_000
        self.latency_timer_ms = latency_timer_ms
        self.lock = threading.Lock()
        self.packets = 0
        self.drop_replies = 0  # fault injection: stay silent for this many packets
        self.drop_probability = drop_probability
        self.dropped = 0
        self._rng = random.Random(seed)
        self._t_couple = clock.monotonic()

    @property
    def s_per_byte(self) -> float:
        if self.transfer_s_per_byte is not None:
            return self.transfer_s_per_byte
        return 10.0 / self.baudrate

    def latency_model(self) -> str:
        return (
            f"fake U2D2: {self.s_per_byte * 1e6:.1f} us per byte each way "
            f"(10 bits at {self.baudrate} baud), FTDI latency timer {self.latency_timer_ms:g} ms "
            "per reply"
        )

    def _receivers(self, sid: int) -> list[SimulatedServo]:
        """Servos that take a packet for ``sid``: that id, and shadows with Secondary ID sid."""
        out = [self.servos[sid]] if sid in self.servos else []
        for s in self.servos.values():
            if s.id != sid and s.table[ct.SECONDARY_ID.address] == sid:
                out.append(s)
        return out

    def _couple(self) -> None:
        """Shadows turn with their primaries; torqued pairs with goals apart strain."""
        now = clock.monotonic()
        dt, self._t_couple = now - self._t_couple, now
        for s in self.servos.values():
            if s.primary is None:
                continue
            p = s.primary
            fighting = s.torque and p.torque and abs(s.goal - p.goal) > s.overload_error_ticks
            s.strain(dt, fighting)
            p.strain(dt, fighting)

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
            self._couple()
            if reply and self.drop_replies > 0:
                self.drop_replies -= 1
                self.dropped += 1
                reply = b""  # e.g. a loose cable: the SDK times out
            elif reply and self.drop_probability and self._rng.random() < self.drop_probability:
                self.dropped += 1
                reply = b""
        wait = self.s_per_byte * (len(packet) + len(reply))
        if reply:
            wait += self.latency_timer_ms * 1e-3
        if wait > 0:
            clock.sleep(wait)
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
                for servo in self._receivers(p[k]):
                    servo.write(addr, p[k + 1 : k + 1 + length])
            return b""
        if inst == INST_WRITE:
            for servo in self._receivers(sid):
                if servo.id != sid:
                    servo.write(p[0] | p[1] << 8, p[2:])  # a shadow: no reply
        servo = self.servos.get(sid)
        if servo is None:
            return b""  # nobody answers: the SDK times out
        if inst == INST_PING:
            return status_packet(sid, servo.status_error, servo.read(0, 2) + bytes([52]))
        if inst == INST_READ:
            addr, length = p[0] | p[1] << 8, p[2] | p[3] << 8
            data = servo.read(addr, length)
            return status_packet(sid, servo.status_error, data)
        if inst == INST_WRITE:
            return status_packet(sid, servo.write(p[0] | p[1] << 8, p[2:]))
        if inst == INST_REBOOT:
            servo.reboot()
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
        self.chain.baudrate = self.baudrate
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


def vx300s_chain(
    ids: tuple[int, ...],
    initial_ticks: list[float] | None = None,
    leader: bool = False,
    shadows: dict[int, int] | None = None,
    drive_modes: tuple[int, ...] | None = None,
    shadow_drive_modes: dict[int, int] | None = None,
) -> list[SimulatedServo]:
    """The servos of a ViperX (XM540 shoulder/elbow) or WidowX leader (XL430), shadows included.

    Each servo is mounted for the given drive mode (a rig whose servos were set up before);
    its Secondary ID starts at the factory value (255). Puppet shoulder and elbow sag when
    torque is off; leaders hold wherever the hand leaves them.
    """
    from gendp_robot.config import SLEEP_POSE_RAD

    initial_ticks = initial_ticks or [ct.CENTER_TICKS] * 7
    drive_modes = drive_modes or (0,) * 7
    shadows = {} if shadows is None else shadows
    shadow_drive_modes = shadow_drive_modes or {}
    models = [1060] * 7 if leader else [1020, 1120, 1120, 1020, 1020, 1020, 1020]
    servos = []
    by_id = {}
    for k, (i, q) in enumerate(zip(ids, initial_ticks)):
        sag = 0.3 if (not leader and k in (1, 2)) else 0.0
        rest = float(ct.rad_to_ticks((*SLEEP_POSE_RAD, 0.0)[k]))
        by_id[i] = SimulatedServo(
            i,
            model=models[k],
            position_ticks=q,
            fall_rad_s=sag,
            rest_ticks=rest,
            mount_drive_mode=drive_modes[k],
        )
        servos.append(by_id[i])
    for shadow, primary in shadows.items():
        p = by_id[primary]
        s = SimulatedServo(
            shadow,
            model=p._get(ct.MODEL_NUMBER),
            position_ticks=p.position,
            mount_drive_mode=shadow_drive_modes.get(shadow, 0),
        )
        s.primary = p
        servos.append(s)
    return servos
