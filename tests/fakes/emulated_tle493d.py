"""An emulated TLE493D-W2B6 register file behind an emulated TCA954x I2C switch.

:class:`EmulatedI2CBus` has the ``smbus2.SMBus`` methods the driver calls (``write_byte``,
``read_byte``, ``write_i2c_block_data``, ``i2c_rdwr`` with real ``smbus2.i2c_msg`` structs,
``close``) and answers them as the hardware does: the switch routes transactions to the devices
on its enabled channels; a sensor NACKs (``OSError(EREMOTEIO)``, what i2c-dev raises) when absent;
reads follow the 1-byte or 2-byte read protocol per MOD1.PR; a master-controlled conversion is
started when a read passes register 05h (TRIG = 10) or before the first MSB (TRIG = 01); the
diagnosis byte carries the bus parity P, FF/CF, PD0/PD3 and a 2-bit frame counter.

Both readouts come from the one register file, as on the chip (TLE493D-W2B6 user manual): a
conversion is 12-bit two's complement at 0.13 mT/LSB, stored as Bx/By/Bz[11:4] in 0x00..0x02 and
the low nibbles in 0x04/0x05. The 12-bit read takes 0x00..0x06; the 8-bit fast read takes only the
MSB registers 0x00..0x02, i.e. the 12-bit code shifted right by 4 (16 × 0.13 = 2.08 mT a step),
with TRIG = 01 so that the read itself starts the next conversion. :attr:`EmulatedTLE493D.
read_lengths` records how many bytes each read took.

Faults are scheduled per sensor (:meth:`EmulatedTLE493D.inject`): ``nack`` (n transactions
NACKed), ``frozen`` (the ADC hangs: no new conversions, frame counter stuck, until the sensor is
re-configured), ``error_value`` (n conversions at -2048 LSB on every axis), ``ff`` (n reads return
0xFF bytes), ``corrupt`` (n reads with one flipped bit, so the bus parity fails), ``vanish``
(gone until :meth:`reappear`). The field comes from ``field_fn(t_ns) -> (3,) mT`` in the sensor's
right-handed frame (the emulated chip reports z negated, as the real left-handed one does).
"""

from __future__ import annotations

import ctypes
import errno
import threading
import time
from collections.abc import Callable

import numpy as np

from joint_calib.collect.backends.tle493d import config_parity, fuse_parity, odd_parity_bit

# Power-on register values (user manual; Infineon's library uses the same).
RESET_VALUES = {
    0x07: 0x80,
    0x08: 0x7F,
    0x09: 0x80,
    0x0A: 0x7F,
    0x0B: 0x80,
    0x0C: 0x7F,
    0x0D: 0x38,
    0x0E: 0x38,
    0x0F: 0x38,
    0x10: 0x01,
    0x12: 0x00,
    0x13: 0x00,
    0x16: 0x09,
}
WRITABLE = set(range(0x07, 0x12)) | {0x13}
IICADR = {0x35: 0b00, 0x22: 0b01, 0x78: 0b10, 0x44: 0b11}


def _nack() -> OSError:
    return OSError(errno.EREMOTEIO, "Remote I/O error")


class EmulatedTLE493D:
    """One sensor's register file and measurement state machine."""

    def __init__(
        self,
        address: int = 0x35,
        field_fn: Callable[[int], np.ndarray] | None = None,
        temperature_c: float = 25.0,
        noise_lsb: float = 0.0,
        seed: int = 0,
        clock: Callable[[], int] = time.time_ns,
    ):
        self.address = address
        self.field_fn = field_fn or (lambda t: np.array([5.0, -3.0, 12.0]))
        self.temperature_c = temperature_c
        self.noise_lsb = noise_lsb
        self.rng = np.random.default_rng(seed)
        self.clock = clock
        self.faults: dict[str, int] = {}
        self.vanished = False
        self.conversions = 0
        self.conversion_times: list[int] = []  # when each conversion happened (the chip's truth)
        self.configures = 0
        self.reads = 0
        self.read_lengths: list[int] = []
        self.power_on()

    # -- lifecycle
    def power_on(self) -> None:
        self.regs = bytearray(0x17)
        for reg, value in RESET_VALUES.items():
            self.regs[reg] = value
        mod1 = IICADR[self.address] << 5
        self.regs[0x11] = mod1 | (fuse_parity(mod1, 0) << 7)
        self.pointer = 0
        self.frame = 0
        self.faults.pop("frozen", None)
        self._update_diag()

    def inject(self, fault: str, count: int = 1) -> None:
        """Schedule a fault: nack, frozen, error_value, ff, corrupt (count = how many)."""
        assert fault in ("nack", "frozen", "error_value", "ff", "corrupt"), fault
        self.faults[fault] = self.faults.get(fault, 0) + count

    def vanish(self) -> None:
        self.vanished = True

    def reappear(self) -> None:
        self.vanished = False
        self.power_on()

    def _take(self, fault: str) -> bool:
        n = self.faults.get(fault, 0)
        if n <= 0:
            return False
        if fault != "frozen":
            self.faults[fault] = n - 1
        return True

    def _check_present(self) -> None:
        if self.vanished or self._take("nack"):
            raise _nack()

    # -- registers
    @property
    def one_byte_read(self) -> bool:
        return bool(self.regs[0x11] & 0x10)

    @property
    def trig(self) -> int:
        return (self.regs[0x10] >> 4) & 0b11

    @property
    def master_controlled(self) -> bool:
        return (self.regs[0x11] & 0b11) == 0b01

    def _config_parity_ok(self) -> bool:
        return config_parity(self.regs, self.regs[0x10]) == (self.regs[0x10] & 1)

    def _fuse_parity_ok(self) -> bool:
        return fuse_parity(self.regs[0x11], self.regs[0x13]) == (self.regs[0x11] >> 7)

    def _update_diag(self) -> None:
        diag = self.frame & 0b11
        diag |= 0x40 if self._fuse_parity_ok() else 0
        diag |= 0x20 if self._config_parity_ok() else 0
        temperature_on = not self.regs[0x10] & 0x80
        diag |= 0x04 | (0x08 if temperature_on else 0)  # conversions complete
        diag |= odd_parity_bit(self.regs[0:5]) << 7
        self.regs[0x06] = diag

    def write(self, register: int, data: list[int]) -> None:
        self._check_present()
        for i, value in enumerate(data):
            reg = register + i
            if reg in WRITABLE:
                self.regs[reg] = value & 0xFF
        self.pointer = register
        if register <= 0x11 < register + len(data):
            # Writing MOD1 restarts the measurement state machine (clears an ADC hang-up).
            self.configures += 1
            self.faults.pop("frozen", None)
        self._update_diag()

    def read(self, n: int) -> bytes:
        self._check_present()
        self.reads += 1
        self.read_lengths.append(n)
        start = 0 if self.one_byte_read else self.pointer
        regs = bytes(self.regs)
        out = bytearray(regs[(start + i) % len(regs)] for i in range(n))
        trig = self.trig if self.master_controlled else 0
        if trig == 0b01 and start == 0:
            self._convert()
        elif trig >= 0b10 and start <= 0x05 < start + n:
            self._convert()
        if self._take("ff"):
            return bytes([0xFF] * n)
        if self._take("corrupt") and n > 1:
            out[1] ^= 0x04  # one bit flipped on the wire in By
        return bytes(out)

    def _convert(self) -> None:
        """A master-controlled conversion of all three axes and the temperature."""
        if self.faults.get("frozen", 0) > 0:
            return  # the ADC hangs: nothing changes, not even the frame counter
        self.conversions += 1
        now = self.clock()
        self.conversion_times.append(now)
        if self._take("error_value"):
            raw = np.array([-2048, -2048, -2048])
        else:
            b = np.asarray(self.field_fn(now), float).copy()
            b[2] = -b[2]  # the chip's own frame is left-handed
            raw = (
                np.round(b / 0.13 + self.rng.normal(0, self.noise_lsb, 3))
                if self.noise_lsb
                else np.round(b / 0.13)
            )
            raw = np.clip(raw, -2047, 2047).astype(int)
        t12 = int(round((self.temperature_c - 25.0) / 0.24 + 1180))
        t10 = (t12 >> 2) & 0x3FF
        bx, by, bz = (int(v) & 0xFFF for v in raw)
        self.regs[0x00] = bx >> 4
        self.regs[0x01] = by >> 4
        self.regs[0x02] = bz >> 4
        self.regs[0x03] = t10 >> 2
        self.regs[0x04] = ((bx & 0xF) << 4) | (by & 0xF)
        self.regs[0x05] = ((t10 & 0b11) << 6) | (IICADR[self.address] << 4) | (bz & 0xF)
        self.frame = (self.frame + 1) & 0b11
        self._update_diag()


class EmulatedSwitch:
    """TCA9546A (4 channels) / TCA9548A (8): a control byte selecting channels."""

    def __init__(self, address: int = 0x70, channels: int = 4):
        self.address, self.channels = address, channels
        self.control = 0
        self.present = True


class EmulatedI2CBus:
    """The ``smbus2.SMBus`` face of an I2C bus with a switch and sensors on its channels."""

    def __init__(self, switch: EmulatedSwitch | None = None):
        self.switch = switch or EmulatedSwitch()
        self.devices: dict[int, list[EmulatedTLE493D]] = {}  # channel -> devices
        self.lock = threading.Lock()
        self.opened = 0
        self.closed = 0
        self.recovery_frames = 0
        self.transactions = 0

    # -- wiring
    def attach(self, channel: int, device: EmulatedTLE493D) -> EmulatedTLE493D:
        self.devices.setdefault(channel, []).append(device)
        return device

    def opener(
        self, expected_bus: int | str | None = None
    ) -> Callable[[int | str], EmulatedI2CBus]:
        """A replacement for ``smbus2.SMBus(bus)``: returns this bus
        (FileNotFoundError otherwise)."""

        def open_bus(bus: int | str) -> EmulatedI2CBus:
            if expected_bus is not None and bus != expected_bus:
                raise FileNotFoundError(
                    errno.ENOENT, "No such file or directory", f"/dev/i2c-{bus}"
                )
            self.opened += 1
            return self

        return open_bus

    def _targets(self, address: int) -> list[EmulatedTLE493D]:
        out = []
        for ch, devs in self.devices.items():
            if self.switch.control & (1 << ch):
                out.extend(d for d in devs if d.address == address)
        return out

    def _device(self, address: int) -> EmulatedTLE493D:
        targets = self._targets(address)
        if not targets:
            raise _nack()
        if len(targets) > 1:
            raise OSError(errno.EIO, "bus collision: two devices answer at this address")
        return targets[0]

    # -- smbus2.SMBus methods the driver uses
    def write_byte(self, i2c_addr: int, value: int, force: bool | None = None) -> None:
        with self.lock:
            self.transactions += 1
            if i2c_addr == self.switch.address and self.switch.present:
                self.switch.control = value & ((1 << self.switch.channels) - 1)
                return
            raise _nack()

    def read_byte(self, i2c_addr: int, force: bool | None = None) -> int:
        with self.lock:
            self.transactions += 1
            if i2c_addr == 0x7F:
                self.recovery_frames += 1
                raise _nack()  # the recovery frame: nobody acknowledges
            if i2c_addr == self.switch.address and self.switch.present:
                return self.switch.control
            return self._device(i2c_addr).read(1)[0]

    def write_i2c_block_data(
        self, i2c_addr: int, register: int, data: list[int], force: bool | None = None
    ) -> None:
        with self.lock:
            self.transactions += 1
            self._device(i2c_addr).write(register, list(data))

    def i2c_rdwr(self, *i2c_msgs: object) -> None:
        from smbus2.smbus2 import I2C_M_RD

        with self.lock:
            self.transactions += 1
            for msg in i2c_msgs:
                dev = self._device(msg.addr)  # type: ignore[attr-defined]
                if msg.flags & I2C_M_RD:  # type: ignore[attr-defined]
                    data = dev.read(msg.len)  # type: ignore[attr-defined]
                    ctypes.memmove(msg.buf, data, len(data))  # type: ignore[attr-defined]
                else:
                    raw = bytes(msg)
                    dev.write(raw[0], list(raw[1:]))

    def close(self) -> None:
        self.closed += 1


def make_joint_bus(
    field_fn: Callable[[int], np.ndarray] | None = None,
    *,
    sensors: int = 4,
    address: int = 0x35,
    switch_address: int = 0x70,
    channels: int = 4,
    noise_lsb: float = 0.0,
    seed: int = 0,
) -> tuple[EmulatedI2CBus, list[EmulatedTLE493D]]:
    """A bus with one switch and ``sensors`` W2B6 at the same address on channels 0..n-1.

    ``field_fn(t_ns) -> (S, 3)`` gives all sensors' fields (right-handed frame, mT).
    """
    bus = EmulatedI2CBus(EmulatedSwitch(switch_address, channels))
    field_fn = field_fn or (lambda t: np.tile([5.0, -3.0, 12.0], (sensors, 1)))
    devs = []
    for k in range(sensors):
        devs.append(
            bus.attach(
                k,
                EmulatedTLE493D(
                    address,
                    field_fn=lambda t, k=k: np.asarray(field_fn(t))[k],
                    noise_lsb=noise_lsb,
                    seed=seed + k,
                ),
            )
        )
    return bus, devs
