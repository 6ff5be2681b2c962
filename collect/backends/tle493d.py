"""TLE493D-W2B6 3-axis Hall sensors over Linux I2C (``smbus2``), each behind a TCA954x switch.

``magnetic.source = "tle493d-i2c"``. The robot's sensors all answer at the same address, so each
hangs on its own channel of a TCA9546A (4 channels) or TCA9548A (8 channels) I2C switch; the
driver selects a sensor's channel, reads it, and moves on.

Register map and protocol (TLE493D-W2B6 user manual; cross-checked against Infineon's
XENSIV TLx493D library and the Roboy firmware):

====== ===================================================================================
0x00   Bx[11:4]        0x01 By[11:4]        0x02 Bz[11:4]        0x03 Temp[9:2]
0x04   Bx[3:0] | By[3:0]                    0x05 Temp[1:0] | ID[1:0] | Bz[3:0]
0x06   Diag: P (bus parity) FF (fuse parity ok) CF (config parity ok) T (test mode)
       PD3 (temperature done) PD0 (Bx done) FRM[1:0] (frame counter)
0x07-  wake-up thresholds (only read here: they enter the configuration parity)
0x0F
0x10   Config: DT AM TRIG[1:0] X2 TL_mag[1:0] CP     0x11 MOD1: FP IICadr[1:0] PR CA INT MODE[1:0]
0x13   MOD2: PRD[2:0] (upper bits)                   0x16 version
====== ===================================================================================

Mode: master-controlled (MODE = 01) with the 1-byte read protocol (PR = 1: every read starts at
0x00 without a register pointer), interrupt off (INT = 1: no pulses on SCL that would collide on a
shared bus) and the ADC triggered *after register 05h is read* (TRIG = 10). So every 7-byte read
returns the conversion the previous read started, never a half-updated one, and the frame counter
FRM must advance by one per read: a counter that stands still is an ADC hang-up, the failure the
field values alone cannot show. Each reading is stamped with the instant its conversion was
triggered (``publish_time``, host clock) and the instant it arrived (``log_time``).

Conversion: 12-bit two's complement per axis at the full-range sensitivity (7.7 LSB/mT, i.e.
``magnetic.lsb_mT`` = 0.13 mT/LSB; the sensor's facts are in :mod:`joint_calib.sensors`, and the
error reading is told apart by :func:`joint_calib.sensors.error_value_mask`); temperature 10 bit,
used as LSB12 with the two low bits zero: T = (t12 - 1180) · 0.24 K + 25 °C. The sensor's frame
is left-handed; ``magnetic.negate_z`` (default true) negates z as the robot's firmware does.

``magnetic.readout_mode = "8bit"``: the fast read. Each poll reads only the three MSB registers
0x00..0x02 (3 bytes instead of 7, so a poll costs about half the bus time and the rate may go
higher, see :func:`~.configuration_tle493d.max_rate_hz`), each an 8-bit two's complement code,
decoded with the 8-bit step (``magnetic.lsb_mT`` of that mode: 16 × 0.13 = 2.08 mT on the
W2B6) at the centre of the step the code stands for (the MSBs truncate the 12-bit code, so the
code's lower edge would be up to a whole step low; the centre is at most half a step off).
The ADC is triggered when a read starts at 0x00 (TRIG = 01), since a 3-byte read never passes
05h; the read returns the conversion the previous read started. The fast read carries no
temperature, frame counter or parity: those are NaN / 0 / not checked, and a run of identical
readings is not taken for a frozen ADC (at 2 mT steps a still joint repeats its reading for
seconds; calibrate judges runs by what it learns from the log).

Faults are data: a NACK (``OSError`` from smbus), all-0xFF bytes, the all-axes -2048 LSB error
value, a frozen frame counter (or a long run of bit-identical readings) and wrong parity or
diagnosis bits each set ``SENSOR_*`` bits of that sensor in that sample; the other sensors keep
logging. A reading is the conversion the previous poll started, so the one right after a NACK
is a poll older than the others': it is dropped (missing) rather than stamped wrongly. After
``magnetic.i2c.reset_after`` bad readings in a row the driver resets the sensor
(an I2C recovery frame, then the whole configuration written again and read back) and flags the
first good reading after it ``SENSOR_RESET``. A sensor that stays dead is retried with back-off.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from joint_calib.errors import DeviceError, require_extra
from joint_calib.sensors import TLE493D_W2B6, ReadoutMode, error_value_mask

from ..devices import Clock, DeviceStatus, MagneticSource, ProbeReport
from ..log_format import (
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
    SENSOR_MISSING,
    SENSOR_PARITY,
    SENSOR_RESET,
    SENSOR_SATURATED,
    SENSOR_STATUS_NAMES,
    MagneticBatch,
)
from .configuration_tle493d import (
    I2C_CLOCK_HZ,
    READ_BYTES,
    TLE493D_W2B6_ADDRESSES,
    TLE493DConfig,
    max_rate_hz,
)
from .ticker import Ticker

# ---- register map (W2B6) ---------------------------------------------------------------------
REG_DIAG = 0x06
REG_CONFIG = 0x10
REG_MOD1 = 0x11
REG_MOD2 = 0x13
REGISTER_COUNT = 0x17  # 0x00..0x16
DATA_BYTES = READ_BYTES["12bit"]  # 0x00..0x06: field, temperature, diagnosis
FAST_BYTES = READ_BYTES["8bit"]  # 0x00..0x02: the MSBs of Bx, By, Bz

_DIAG = {name: mask for name, (reg, mask) in TLE493D_W2B6.diagnosis_bits.items()}
assert {reg for reg, _ in TLE493D_W2B6.diagnosis_bits.values()} == {REG_DIAG}
DIAG_P = _DIAG["P"]
DIAG_FF = _DIAG["FF"]
DIAG_CF = _DIAG["CF"]
DIAG_T = _DIAG["T"]
DIAG_PD3 = _DIAG["PD3"]
DIAG_PD0 = _DIAG["PD0"]
DIAG_FRM = _DIAG["FRM"]

CONFIG_TRIG_AFTER_05 = 0b10 << 4
CONFIG_TRIG_BEFORE_MSB = 0b01 << 4  # the fast read never reaches 05h
CONFIG_CP = 0x01
MOD1_FP = 0x80
MOD1_PR_1BYTE = 0x10
MOD1_INT_DISABLED = 0x04
MOD1_MODE_MASTER_CONTROLLED = 0x01
MOD2_PRD_MASK = 0xE0

IICADR_BITS = {0x35: 0b00, 0x22: 0b01, 0x78: 0b10, 0x44: 0b11}  # W2B6-A0..A3
assert set(IICADR_BITS) == set(TLE493D_W2B6_ADDRESSES)

TEMP_LSB12_K = 0.24
TEMP_OFFSET_LSB12 = 1180
TEMP_REF_C = 25.0

TRIGGER_AFTER_NS = round(7 * 9 / I2C_CLOCK_HZ * 1e9)  # address + 0x00..0x05, 9 clocks a byte
TRIGGER_BEFORE_MSB_NS = round(1 * 9 / I2C_CLOCK_HZ * 1e9)  # after the address byte
RECOVERY_ADDRESS = 0x7F  # address byte 0xFF (0x7F + read bit): makes a hung sensor release SDA
FROZEN_IDENTICAL_RUN = 25
"""Bit-identical raw readings in a row that count as frozen even if FRM moves: with ~1 LSB of
noise per axis a live sensor repeats all three axes a few times at most."""
MAX_RESET_BACKOFF = 64
"""A sensor that stays dead is retried after reset_after · 2^k bad readings, k capped here."""


class SMBusLike(Protocol):
    """The part of ``smbus2.SMBus`` this driver uses (what the test emulator implements)."""

    def write_byte(self, i2c_addr: int, value: int, force: bool | None = None) -> None: ...
    def read_byte(self, i2c_addr: int, force: bool | None = None) -> int: ...
    def write_i2c_block_data(
        self, i2c_addr: int, register: int, data: list[int], force: bool | None = None
    ) -> None: ...
    def i2c_rdwr(self, *i2c_msgs: Any) -> None: ...
    def close(self) -> None: ...


def _smbus2() -> Any:
    return require_extra("smbus2", extra="robot", purpose='magnetic.source = "tle493d-i2c"')


def _open_smbus(bus: int | str) -> SMBusLike:
    return _smbus2().SMBus(bus)


# The seam the tests replace: how a bus is opened. The code above it is the code on the robot.
open_bus: Callable[[int | str], SMBusLike] = _open_smbus


def _read_block(bus: SMBusLike, address: int, n: int) -> bytes:
    """A plain I2C read of ``n`` bytes (the 1-byte read protocol: no register pointer)."""
    msg = _smbus2().i2c_msg.read(address, n)
    bus.i2c_rdwr(msg)
    return bytes(msg)


# ---- pure helpers (unit-tested directly) -----------------------------------------------------


def _popcount_parity(values: bytes | list[int]) -> int:
    acc = 0
    for v in values:
        acc ^= v
    return bin(acc & 0xFF).count("1") & 1


def odd_parity_bit(values: bytes | list[int]) -> int:
    """The bit that makes the number of ones in ``values`` plus itself odd."""
    return _popcount_parity(values) ^ 1


def config_parity(regs: bytes | list[int], config_without_cp: int) -> int:
    """CP: odd parity over 0x07..0x0C, 0x0D without WA, 0x0E without TST, 0x0F without PH and
    the Config register itself (user manual; Infineon's library computes it the same way)."""
    covered = [
        *regs[0x07:0x0D],
        regs[0x0D] & 0x7F,
        regs[0x0E] & 0x3F,
        regs[0x0F] & 0x3F,
        config_without_cp & 0xFE,
    ]
    return odd_parity_bit(covered)


def fuse_parity(mod1_without_fp: int, mod2: int) -> int:
    """FP: odd parity over MOD1 and the PRD bits of MOD2."""
    return odd_parity_bit([mod1_without_fp & 0x7F, mod2 & MOD2_PRD_MASK])


def bus_parity_ok(data: bytes) -> bool:
    """P in 0x06: odd parity over the data registers 0x00-0x04 together with P, the check
    Infineon's XENSIV TLx493D library applies to every read (``hasValidBusParity``)."""
    return odd_parity_bit(data[0:5]) == ((data[REG_DIAG] & DIAG_P) >> 7)


def _sign12(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, np.int32) & 0xFFF
    return np.where(v >= 0x800, v - 0x1000, v)


def decode_w2b6(data: bytes | np.ndarray) -> dict[str, np.ndarray]:
    """Raw fields of register blocks starting at 0x00, shape ``(..., ≥7)`` → arrays (vectorised).

    Returns ``raw`` (…, 3) int LSB, ``temp12`` (…,) int LSB12, ``frame`` (…,) and ``diag`` (…,).
    """
    d = np.asarray(bytearray(data) if isinstance(data, bytes | bytearray) else data, np.int32)
    bx = _sign12((d[..., 0] << 4) | (d[..., 4] >> 4))
    by = _sign12((d[..., 1] << 4) | (d[..., 4] & 0x0F))
    bz = _sign12((d[..., 2] << 4) | (d[..., 5] & 0x0F))
    t10 = (d[..., 3] << 2) | (d[..., 5] >> 6)
    t10 = np.where(t10 >= 0x200, t10 - 0x400, t10)  # 10-bit two's complement
    return {
        "raw": np.stack([bx, by, bz], axis=-1),
        "temp12": t10 * 4,
        "frame": d[..., REG_DIAG] & DIAG_FRM,
        "diag": d[..., REG_DIAG],
    }


def decode_w2b6_fast(data: bytes | np.ndarray) -> np.ndarray:
    """The 8-bit fast read (MSB registers 0x00..0x02, shape ``(..., ≥3)``) → ``(..., 3)`` codes,
    8-bit two's complement (vectorised)."""
    d = np.asarray(bytearray(data) if isinstance(data, bytes | bytearray) else data, np.int32)
    msb = d[..., :3] & 0xFF
    return np.where(msb >= 0x80, msb - 0x100, msb)


def temperature_c(temp12: np.ndarray) -> np.ndarray:
    return (np.asarray(temp12, float) - TEMP_OFFSET_LSB12) * TEMP_LSB12_K + TEMP_REF_C


# ---- the switch and one sensor -----------------------------------------------------------------


class TCA954x:
    """TCA9546A / TCA9548A: one control byte, bit n enables channel n."""

    def __init__(self, bus: SMBusLike, address: int = 0x70, channels: int = 4):
        self.bus, self.address, self.channels = bus, address, channels

    def select(self, channel: int | None) -> None:
        """Enable exactly ``channel`` (``None``: disable all). Raises ``OSError`` on a NACK."""
        self.bus.write_byte(self.address, 0 if channel is None else 1 << channel)

    def selected(self) -> int:
        return self.bus.read_byte(self.address)


@dataclass
class SensorReading:
    field_mT: np.ndarray  # (3,) float, NaN where missing; sensor frame (z negated if asked)
    temperature_c: float
    frame: int
    status: int
    trigger_ns: int | None  # when this reading's conversion was started (host clock)
    fresh: bool = True  # its conversion was started by the previous poll (not by an older one)


class SensorInitError(Exception):
    """A sensor answered but did not take its configuration."""


class TLE493D:
    """One TLE493D-W2B6 behind a switch channel: configure, read, reset. Reads never raise."""

    def __init__(
        self,
        bus: SMBusLike,
        switch: TCA954x,
        channel: int,
        address: int,
        clock: Clock,
        *,
        lsb_mT: float = TLE493D_W2B6.step_mT("12bit"),
        range_mT: float = TLE493D_W2B6.range_mT,
        negate_z: bool = True,
        check_parity: bool = True,
        readout_mode: ReadoutMode = "12bit",
    ):
        if address not in IICADR_BITS:
            raise ValueError(f"address {address:#04x} is not a TLE493D-W2B6 address")
        self.bus, self.switch, self.channel, self.address, self.clock = (
            bus,
            switch,
            channel,
            address,
            clock,
        )
        self.lsb_mT, self.range_mT, self.negate_z, self.check_parity = (
            lsb_mT,
            range_mT,
            negate_z,
            check_parity,
        )
        self.readout_mode: ReadoutMode = readout_mode
        self.fast = readout_mode == "8bit"
        self.mod1 = 0
        self.config = 0
        self._last_frame: int | None = None
        self._last_raw: bytes | None = None
        self._identical = 0
        self._trigger_ns: int | None = None
        self._last_read_ok = False

    # -- configuration
    def configure(self) -> None:
        """Master-controlled mode, 1-byte reads, no interrupt, ADC triggered after 05h.

        Raises ``OSError`` (no answer) or :class:`SensorInitError` (wrong read-back)."""
        self.switch.select(self.channel)
        mod1 = (
            (IICADR_BITS[self.address] << 5)
            | MOD1_PR_1BYTE
            | MOD1_INT_DISABLED
            | MOD1_MODE_MASTER_CONTROLLED
        )
        mod1 |= fuse_parity(mod1, 0) << 7  # PRD is 000 after power-up; checked below
        self.bus.write_i2c_block_data(self.address, REG_MOD1, [mod1])
        regs = _read_block(self.bus, self.address, REGISTER_COUNT)
        fp = fuse_parity(mod1, regs[REG_MOD2])
        if fp != (mod1 >> 7):
            mod1 = (mod1 & 0x7F) | (fp << 7)
            self.bus.write_i2c_block_data(self.address, REG_MOD1, [mod1])
        config = CONFIG_TRIG_BEFORE_MSB if self.fast else CONFIG_TRIG_AFTER_05
        config |= config_parity(regs, config)
        self.bus.write_i2c_block_data(self.address, REG_CONFIG, [config])
        # This read starts at 0x00 and passes 05h, so it starts the first conversion either way.
        t0 = self.clock.now_ns()
        regs = _read_block(self.bus, self.address, REGISTER_COUNT)
        self._trigger_ns = t0 + (TRIGGER_BEFORE_MSB_NS if self.fast else TRIGGER_AFTER_NS)
        if regs[REG_MOD1] != mod1 or regs[REG_CONFIG] != config:
            raise SensorInitError(
                f"read back MOD1 {regs[REG_MOD1]:#04x} / Config {regs[REG_CONFIG]:#04x}, "
                f"wrote {mod1:#04x} / {config:#04x}"
            )
        diag = regs[REG_DIAG]
        if not (diag & DIAG_FF and diag & DIAG_CF) or diag & DIAG_T:
            raise SensorInitError(
                f"diagnosis {diag:#04x}: fuse/config parity not confirmed or test mode set"
            )
        self.mod1, self.config = mod1, config
        self._last_read_ok = True  # the read above started the conversion the next read returns
        self._last_frame = diag & DIAG_FRM
        self._last_raw, self._identical = None, 0

    def recover(self) -> None:
        """I2C recovery frame (address byte 0xFF): nobody acknowledges it; a sensor that holds
        SDA low lets go. The full W2B6 reset sequence (0xFF 0xFF 0x00 0x00) is known to lock the
        W2B6 up (Infineon's Arduino library notes it), so only the recovery frame is sent."""
        for _ in range(2):
            try:
                self.bus.read_byte(RECOVERY_ADDRESS)
            except OSError:
                pass

    def reset(self) -> None:
        """Recover the bus and write the whole configuration again (raises like
        :meth:`configure`)."""
        self.switch.select(self.channel)
        self.recover()
        self.configure()

    # -- reading
    def read(self) -> SensorReading:
        trigger, fresh = self._trigger_ns, self._last_read_ok
        try:
            self.switch.select(self.channel)
            t0 = self.clock.now_ns()
            data = _read_block(self.bus, self.address, FAST_BYTES if self.fast else DATA_BYTES)
        except OSError:
            self._last_read_ok = False
            return SensorReading(np.full(3, np.nan), np.nan, 0, SENSOR_MISSING, None, False)
        # The chip starts the next conversion once 05h is out (the address byte and six data
        # bytes after t0), or in the fast read right after the address byte. Stamped from t0,
        # not from "after the call", which a busy interpreter can delay by milliseconds.
        self._trigger_ns = t0 + (TRIGGER_BEFORE_MSB_NS if self.fast else TRIGGER_AFTER_NS)
        self._last_read_ok = True
        reading = (
            self._interpret_fast(data, trigger) if self.fast else self._interpret(data, trigger)
        )
        reading.fresh = fresh
        return reading

    def _interpret(self, data: bytes, trigger_ns: int | None) -> SensorReading:
        dec = decode_w2b6(data)
        raw = dec["raw"].astype(float)
        frame = int(dec["frame"])
        diag = int(dec["diag"])
        status = 0
        if all(b == 0xFF for b in data):
            # Floating bus or a device that answers with nothing: no measurement at all.
            self._last_raw = None
            return SensorReading(np.full(3, np.nan), np.nan, frame, SENSOR_ERROR_VALUE, trigger_ns)
        field = raw * self.lsb_mT
        if self.negate_z:
            field[2] = -field[2]
        if error_value_mask(field, self.lsb_mT):
            status |= SENSOR_ERROR_VALUE
        if not status & SENSOR_ERROR_VALUE and np.any(np.abs(field) >= self.range_mT):
            status |= SENSOR_SATURATED
        if self._last_frame is not None and frame == self._last_frame:
            status |= SENSOR_FROZEN
        self._last_frame = frame
        raw_bytes = bytes(data[:6])
        self._identical = self._identical + 1 if raw_bytes == self._last_raw else 0
        self._last_raw = raw_bytes
        if self._identical >= FROZEN_IDENTICAL_RUN:
            status |= SENSOR_FROZEN
        if self.check_parity:
            bad = not bus_parity_ok(data)
            bad |= not (diag & DIAG_FF and diag & DIAG_CF and diag & DIAG_PD0 and diag & DIAG_PD3)
            bad |= bool(diag & DIAG_T)
            if bad:
                status |= SENSOR_PARITY
        temp = float(temperature_c(dec["temp12"]))
        return SensorReading(field, temp, frame, status, trigger_ns)

    def _interpret_fast(self, data: bytes, trigger_ns: int | None) -> SensorReading:
        """The 8-bit fast read: three MSB codes, no temperature, counter or parity."""
        if all(b == 0xFF for b in data):
            # A floating bus reads 0xFF; a real field of -1 code on every axis is told apart
            # by nothing in the fast read, so it is taken for the bus fault it usually is.
            return SensorReading(np.full(3, np.nan), np.nan, 0, SENSOR_ERROR_VALUE, trigger_ns)
        code = decode_w2b6_fast(data)
        field = code.astype(float) * self.lsb_mT
        if self.negate_z:
            field[2] = -field[2]
        status = 0
        if error_value_mask(field, self.lsb_mT, "8bit"):
            status |= SENSOR_ERROR_VALUE
        elif np.any(np.abs(field) >= self.range_mT):
            status |= SENSOR_SATURATED
        else:
            # The MSBs are the 12-bit code shifted right by 4 (rounded towards minus infinity):
            # the field lies in [code, code + 1) steps, so its centre is the unbiased reading
            # (at most half a step off, 1.04 mT on the W2B6, instead of up to a whole step).
            field += np.array([0.5, 0.5, -0.5 if self.negate_z else 0.5]) * self.lsb_mT
        return SensorReading(field, float("nan"), 0, status, trigger_ns)


# ---- the magnetic source ------------------------------------------------------------------------


BAD_BITS = SENSOR_MISSING | SENSOR_ERROR_VALUE | SENSOR_FROZEN | SENSOR_PARITY


def _readings(n: int) -> str:
    return f"{n} bad reading" + ("" if n == 1 else "s")


def _status_text(bits: int) -> str:
    return "+".join(name for bit, name in SENSOR_STATUS_NAMES.items() if bits & bit) or "ok"


class TLE493DMagneticSource(MagneticSource):
    """All sensors of the joint read in turn at ``magnetic.rate_hz`` on the recorder's clock."""

    def __init__(
        self,
        cfg: TLE493DConfig,
        clock: Clock,
        *,
        bus_opener: Callable[[int | str], SMBusLike] | None = None,
    ):
        super().__init__()
        self.cfg, self.clock = cfg, clock
        self.rate_hz = cfg.rate_hz
        self.sensor_ids = list(cfg.sensor_ids)
        self._open = bus_opener
        self.bus: SMBusLike | None = None
        self.switch: TCA954x | None = None
        self.sensors: list[TLE493D] = []
        self._bad = np.zeros(len(self.sensor_ids), int)
        self._next_reset = np.full(len(self.sensor_ids), self.cfg.reset_after)
        self._resets_failed = np.zeros(len(self.sensor_ids), int)
        self._just_reset = np.zeros(len(self.sensor_ids), bool)
        self._events: list[tuple[int, str, str]] = []
        self._ticker = Ticker(clock, self.rate_hz)
        self.resets = 0

    @classmethod
    def probe(cls, config: TLE493DConfig | None) -> ProbeReport:
        """Scan the rig's bus channel by channel (read-only probes) and check its sensors.

        Without a rig nothing is scanned: a probe writes the switch's control byte, and an
        unknown bus may hold something else at that address."""
        if config is None:
            return ProbeReport()
        return _probe_bus(config, open_bus)

    def _where(self, k: int) -> str:
        s = self.cfg.sensors[k]
        return f"sensor {self.sensor_ids[k]} (channel {s.channel}, address {s.address:#04x})"

    def connect(self) -> None:
        bus_name = bus_path(self.cfg.bus)
        self.bus = open_bus_checked(self.cfg.bus, self._open or open_bus)
        channels = self.cfg.channels
        self.switch = TCA954x(self.bus, self.cfg.switch_address, channels)
        try:
            self.switch.select(None)
        except OSError:
            self._close_bus()
            raise DeviceError(
                f"magnetic.i2c.switch_address: no {self.cfg.switch.upper()} answers at "
                f"{self.cfg.switch_address:#04x} on {bus_name}; check the wiring or the address "
                "(joint-calib devices lists what answers)"
            ) from None
        m = self.cfg
        self.sensors = [
            TLE493D(
                self.bus,
                self.switch,
                s.channel,
                s.address,
                self.clock,
                lsb_mT=m.lsb_mT,
                range_mT=m.range_mT,
                negate_z=m.negate_z,
                check_parity=self.cfg.check_parity,
                readout_mode=m.readout_mode,
            )
            for s in self.cfg.sensors
        ]
        missing = []
        for k, sensor in enumerate(self.sensors):
            try:
                sensor.configure()
            except OSError:
                missing.append(self._where(k) + " does not answer")
            except SensorInitError as exc:
                missing.append(f"{self._where(k)} rejected its configuration ({exc})")
        if missing:
            self._close_bus()
            found = scan_bus(
                self._open or open_bus, self.cfg.bus, self.cfg.switch_address, channels
            )
            seen = ", ".join(f"ch{c}:{a:#04x}" for c, a in found) or "none"
            raise DeviceError(
                f"magnetic.i2c.sensors: {missing[0]}"
                + (f" (+{len(missing) - 1} more)" if len(missing) > 1 else "")
                + f"; TLE493D found on {bus_name}: {seen}"
            )
        self._deselect()
        self._connected = True

    def _deselect(self) -> None:
        try:
            assert self.switch is not None
            self.switch.select(None)
        except OSError:
            pass

    def _close_bus(self) -> None:
        if self.bus is not None:
            try:
                self.bus.close()
            finally:
                self.bus = None

    def disconnect(self) -> None:
        if self.bus is not None:
            self._deselect()
            self._close_bus()
        self._connected = False

    def describe(self) -> dict[str, Any]:
        return {
            "backend": "tle493d-i2c",
            "variant": self.cfg.variant,
            "bus": self.cfg.bus,
            "switch": self.cfg.switch,
            "switch_address": self.cfg.switch_address,
            "sensors": [
                {"id": i, "channel": s.channel, "address": s.address}
                for i, s in zip(self.sensor_ids, self.cfg.sensors, strict=True)
            ],
            "mode": readout_text(self.cfg),
            "readout_mode": self.cfg.readout_mode,
            "lsb_mT": self.cfg.lsb_mT,
            "max_rate_hz": round(max_rate_hz(self.cfg.readout_mode, len(self.cfg.sensors)), 1),
            "negate_z": self.cfg.negate_z,
        }

    def status(self) -> DeviceStatus:
        bad = [self.sensor_ids[k] for k in range(len(self._bad)) if self._bad[k]]
        return DeviceStatus(
            self.name,
            "degraded" if bad else "ok",
            f"bad sensors {bad}" if bad else "",
            {"resets": self.resets},
        )

    def drain_events(self) -> list[tuple[int, str, str]]:
        events, self._events = self._events, []
        return events

    # -- reading
    def read(self) -> MagneticBatch:
        self._ticker.wait()
        readings = [sensor.read() for sensor in self.sensors]
        log_t = self.clock.now_ns()
        self._deselect()
        s = len(self.sensors)
        field = np.array([r.field_mT for r in readings], np.float32).reshape(1, s, 3)
        status = np.array([[r.status for r in readings]], np.uint32)
        temp = np.array([[r.temperature_c for r in readings]], np.float32)
        frame = np.array([[r.frame for r in readings]], np.uint32)
        have = np.array(
            [r.trigger_ns is not None and not r.status & SENSOR_MISSING for r in readings]
        )
        fresh = have & np.array([r.fresh for r in readings])
        # fresh readings have a trigger time (``have``)
        trig = [
            r.trigger_ns
            for r, ok in zip(readings, fresh, strict=True)
            if ok and r.trigger_ns is not None
        ]
        publish = int(np.median(trig)) if trig else log_t
        self._supervise(status[0], log_t)
        # After a NACK a sensor's next reading is the conversion its last good read started, a
        # poll (or more) older than its neighbours': it cannot share their publish time, so it is
        # dropped as missing (not counted against the sensor: it answered).
        stale = have & ~fresh
        if stale.any():
            status[0, stale] = (status[0, stale] & ~np.uint32(SENSOR_RESET)) | SENSOR_MISSING
            field[0, stale] = np.nan
            temp[0, stale] = np.nan
        return MagneticBatch(
            np.array([log_t], np.int64), np.array([publish], np.int64), field, status, temp, frame
        )

    def _supervise(self, status: np.ndarray, t_ns: int) -> None:
        """Count bad readings per sensor; reset a sensor that keeps failing (in place)."""
        for k, bits in enumerate(status.tolist()):
            if bits & BAD_BITS:
                self._bad[k] += 1
                if self._bad[k] >= self._next_reset[k]:
                    self._reset(k, bits, t_ns)
                continue
            if self._just_reset[k]:
                status[k] |= SENSOR_RESET
                self._just_reset[k] = False
            if self._bad[k]:
                self._events.append(
                    (t_ns, "INFO", f"{self._where(k)}: good again after {_readings(self._bad[k])}")
                )
            self._bad[k] = 0
            self._next_reset[k] = self.cfg.reset_after
            self._resets_failed[k] = 0

    def _reset(self, k: int, bits: int, t_ns: int) -> None:
        self.resets += 1
        try:
            self.sensors[k].reset()
        except (OSError, SensorInitError) as exc:
            self._resets_failed[k] += 1
            back = min(2 ** int(self._resets_failed[k]), MAX_RESET_BACKOFF)
            self._next_reset[k] = self._bad[k] + self.cfg.reset_after * back
            why = "no answer" if isinstance(exc, OSError) else str(exc)
            self._events.append(
                (
                    t_ns,
                    "ERROR",
                    f"{self._where(k)}: {_readings(self._bad[k])} ({_status_text(bits)}); "
                    f"reset failed ({why}), retrying after {self.cfg.reset_after * back} more",
                )
            )
        else:
            self._just_reset[k] = True
            self._next_reset[k] = self._bad[k] + self.cfg.reset_after
            self._events.append(
                (
                    t_ns,
                    "WARNING",
                    f"{self._where(k)}: {_readings(self._bad[k])} ({_status_text(bits)}); "
                    "reset and re-initialised",
                )
            )


def readout_text(cfg: TLE493DConfig) -> str:
    """The readout in use, in words (``describe``, ``joint-calib devices``)."""
    if cfg.readout_mode == "8bit":
        how = "8-bit fast read of the MSB registers 0x00-0x02, ADC trigger before the first MSB"
    else:
        how = "12-bit read of 0x00-0x06, ADC trigger after 05h"
    return (
        f"master-controlled, 1-byte read protocol, {how}: {cfg.lsb_mT:g} mT/step, "
        f"up to {max_rate_hz(cfg.readout_mode, len(cfg.sensors)):.0f} Hz for "
        f"{len(cfg.sensors)} sensors"
    )


def bus_path(bus: int | str) -> str:
    return bus if isinstance(bus, str) else f"/dev/i2c-{bus}"


def open_bus_checked(
    bus: int | str, opener: Callable[[int | str], SMBusLike] | None = None
) -> SMBusLike:
    """Open the bus, or a one-line :class:`DeviceError` saying why not and what to do."""
    name = bus_path(bus)
    try:
        return (opener or open_bus)(bus)
    except FileNotFoundError:
        raise DeviceError(
            f"magnetic.i2c.bus: no I2C bus {name}; enable I2C on this computer or set the bus "
            'number (ls /dev/i2c-*), or set magnetic.source = "sim"'
        ) from None
    except PermissionError:
        raise DeviceError(
            f"magnetic.i2c.bus: no permission to open {name}; add your user to the 'i2c' group"
        ) from None
    except OSError as exc:
        raise DeviceError(
            f"magnetic.i2c.bus: cannot open {name} ({os.strerror(exc.errno or 0)})"
        ) from None


# ---- discovery (joint-calib devices) -------------------------------------------------------------


def scan_bus(
    opener: Callable[[int | str], SMBusLike], bus: int | str, switch_address: int, channels: int
) -> list[tuple[int, int]]:
    """``(channel, address)`` of every TLE493D-W2B6 address that answers, channel by channel.

    Probes with a 1-byte read (as ``i2cdetect`` does in this address range); never writes to a
    sensor. Returns ``[]`` if the bus or the switch is absent.
    """
    try:
        handle = opener(bus)
    except OSError:
        return []
    found: list[tuple[int, int]] = []
    try:
        switch = TCA954x(handle, switch_address, channels)
        for ch in range(channels):
            try:
                switch.select(ch)
            except OSError:
                return found
            for address in IICADR_BITS:
                try:
                    handle.read_byte(address)
                except OSError as exc:
                    if exc.errno not in (
                        None,
                        errno.EREMOTEIO,
                        errno.ENXIO,
                        errno.EIO,
                        errno.ETIMEDOUT,
                        errno.EAGAIN,
                    ):
                        raise
                    continue
                found.append((ch, address))
        try:
            switch.select(None)
        except OSError:
            pass
    finally:
        handle.close()
    return found


def _probe_bus(cfg: TLE493DConfig, opener: Callable[[int | str], SMBusLike]) -> ProbeReport:
    try:
        open_bus_checked(cfg.bus, opener).close()
    except DeviceError as exc:
        return ProbeReport(
            report={"i2c": {"bus": cfg.bus, "error": str(exc), "readout_mode": cfg.readout_mode}},
            lines=[f"I2C: {exc}", f"  readout configured: {readout_text(cfg)}"],
            problems=[str(exc)],
        )
    found = scan_bus(opener, cfg.bus, cfg.switch_address, cfg.channels)
    configured = [
        {"sensor_id": sid, "channel": s.channel, "address": f"{s.address:#04x}"}
        | {"found": (s.channel, s.address) in found}
        for sid, s in zip(cfg.sensor_ids, cfg.sensors, strict=True)
    ]
    where = ", ".join(f"channel {c}: {a:#04x}" for c, a in found) or "none"
    lines = [
        f"I2C bus {cfg.bus}, {cfg.switch} at {cfg.switch_address:#04x}: TLE493D found on {where}",
        f"  readout: {readout_text(cfg)} (magnetic.readout_mode = {cfg.readout_mode!r}, "
        f"magnetic.rate_hz = {cfg.rate_hz:g})",
    ]
    lines += [
        f"  sensor {s['sensor_id']}: channel {s['channel']} address {s['address']}: "
        f"{'ok' if s['found'] else 'MISSING'}"
        for s in configured
    ]
    return ProbeReport(
        report={
            "i2c": {
                "bus": cfg.bus,
                "switch": cfg.switch,
                "switch_address": f"{cfg.switch_address:#04x}",
                "found": [{"channel": c, "address": f"{a:#04x}"} for c, a in found],
                "configured": configured,
                "readout_mode": cfg.readout_mode,
                "lsb_mT": cfg.lsb_mT,
                "rate_hz": cfg.rate_hz,
                "max_rate_hz": round(max_rate_hz(cfg.readout_mode, len(cfg.sensors)), 1),
            }
        },
        lines=lines,
        problems=[
            f"magnetic.i2c.sensors: sensor {s['sensor_id']} (channel {s['channel']}, "
            f"address {s['address']}) does not answer"
            for s in configured
            if not s["found"]
        ],
    )
