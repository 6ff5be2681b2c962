"""The Hall sensors' facts, in one place: steps per readout mode, range, error value, diagnosis
bits.

Every stage that needs a fact about the sensors (the simulator, the I2C driver, the importers,
the cleaning in ``calibrate``, the fault injection in ``evaluate``) reads it from here, and every
detector of the error value is :func:`error_value_mask`.

Sources:

* TLE493D-W2B6 (the socket PCB of Roboy 3.0): Infineon, *TLE493D-W2B6 User Manual* and data sheet.
  12-bit two's complement per axis; full-range sensitivity 7.7 LSB/mT, i.e. 0.13 mT/LSB, ±160 mT.
  The 8-bit short read keeps the 8 most significant bits: 16 × 0.13 = 2.08 mT per step. The sensor's
  error reading is -2048 LSB (code 0x800) on every axis, -266.24 mT at 0.13 mT/LSB. Diagnosis
  register 0x06: P (bus parity), FF (fuse parity ok), CF (configuration parity ok), T (test mode),
  PD3/PD0 (conversion done), FRM[1:0] (frame counter).
* TLV493D-A1B6 (Roboy's earlier ball-sensor boards): Infineon, *TLV493D-A1B6 User Manual*.
  12-bit two's complement at 0.098 mT/LSB, ±130 mT; in the fast 8-bit read the step is 1.56 mT
  (16 × 0.098, as the recordings show). Register 0x03 holds FRM (2-bit frame counter) and CH
  (channel); register 0x05 T (test mode), FF (fuse parity) and PD (conversion done). Its
  saturated/erroneous code is the same full-scale negative -2048 LSB (0x800) on every axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

ReadoutMode = Literal["12bit", "8bit"]
ERROR_CODE_12BIT = -2048  # 0x800 in 12-bit two's complement: the sensors' error reading


@dataclass(frozen=True)
class HallVariant:
    """One sensor part: its steps per readout mode, its range and its diagnosis bits."""

    name: str
    lsb_mT: dict[str, float]  # readout mode -> field per step
    range_mT: float
    diagnosis_bits: dict[str, tuple[int, int]]  # name -> (register, mask) of a diagnosis/status bit
    frame_counter_bits: int = 2

    def step_mT(self, mode: ReadoutMode = "12bit") -> float:
        try:
            return self.lsb_mT[mode]
        except KeyError:
            raise ValueError(
                f"{self.name} has no readout mode {mode!r} (has {sorted(self.lsb_mT)})"
            ) from None

    def error_value_mT(self, mode: ReadoutMode = "12bit") -> float:
        """The field that the error reading decodes to, on every axis."""
        return error_value_mT(self.step_mT(mode), mode)


TLE493D_W2B6 = HallVariant(
    name="TLE493D-W2B6",
    lsb_mT={"12bit": 0.13, "8bit": 2.08},
    range_mT=160.0,
    diagnosis_bits={
        name: (0x06, mask)
        for name, mask in {
            "P": 0x80,
            "FF": 0x40,
            "CF": 0x20,
            "T": 0x10,
            "PD3": 0x08,
            "PD0": 0x04,
            "FRM": 0x03,
        }.items()
    },
)
TLV493D_A1B6 = HallVariant(
    name="TLV493D-A1B6",
    lsb_mT={"12bit": 0.098, "8bit": 1.56},
    range_mT=130.0,
    diagnosis_bits={
        "FRM": (0x03, 0x0C),
        "CH": (0x03, 0x03),
        "T": (0x05, 0x40),
        "FF": (0x05, 0x20),
        "PD": (0x05, 0x10),
    },
)
VARIANTS: dict[str, HallVariant] = {v.name: v for v in (TLE493D_W2B6, TLV493D_A1B6)}
DEFAULT_VARIANT = TLE493D_W2B6

# When a log says nothing about its sensors (older or foreign logs): the TLE493D-W2B6 in 12 bits.
DEFAULT_LSB_MT = TLE493D_W2B6.lsb_mT["12bit"]
DEFAULT_RANGE_MT = TLE493D_W2B6.range_mT


def variant(name: str) -> HallVariant:
    """A part by name (``"TLE493D-W2B6"``; the short ``"W2B6"`` / ``"A1B6"`` also work)."""
    for v in VARIANTS.values():
        if name in (v.name, v.name.split("-")[-1]):
            return v
    raise ValueError(f"unknown Hall sensor {name!r}; expected one of {sorted(VARIANTS)}")


def error_code(mode: ReadoutMode = "12bit") -> int:
    """The error reading in the mode's own steps (the 8-bit read keeps the top 8 bits of 0x800)."""
    return ERROR_CODE_12BIT if mode == "12bit" else ERROR_CODE_12BIT >> 4


def error_value_mT(lsb_mT: float, mode: ReadoutMode = "12bit") -> float:
    return error_code(mode) * lsb_mT


def code_limit(mode: ReadoutMode = "12bit") -> int:
    """The largest positive code of a readout mode (two's complement: 2047 in 12 bits, 127 in 8)."""
    return (1 << 11) - 1 if mode == "12bit" else (1 << 7) - 1


def quantise(field_mT: np.ndarray, lsb_mT: float, mode: ReadoutMode = "12bit") -> np.ndarray:
    """The codes a sensor reports for a field (mT), before clipping to its range.

    12 bits: the nearest step. 8 bits: the conversion is the same 12-bit one (step
    ``lsb_mT / 16``), and the fast read returns only its 8 most significant bits (the MSB
    registers Bx[11:4], By[11:4], Bz[11:4] of both parts' register maps), so the code is that
    12-bit code shifted right by 4, i.e. rounded towards minus infinity.
    """
    # far beyond any range, so a wild input cannot overflow the integer cast
    big = float(1 << 40)
    field_mT = np.asarray(field_mT, dtype=np.float64)
    if mode == "12bit":
        return np.round(np.clip(field_mT / lsb_mT, -big, big)).astype(np.int64)
    code12 = np.round(np.clip(field_mT / (lsb_mT / 16.0), -big, big)).astype(np.int64)
    return code12 >> 4


def error_value_tolerance_mT(lsb_mT: float) -> float:
    """How far from the error value an axis may read and still count as it: half a step."""
    return 0.5 * abs(lsb_mT)


def error_value_floor_mT(lsb_mT: float, mode: ReadoutMode = "12bit") -> float:
    """The smallest magnitude any axis of an error reading has (:func:`error_value_mask`): a
    reading whose every axis is smaller is not the error value."""
    return abs(error_value_mT(lsb_mT, mode)) - error_value_tolerance_mT(lsb_mT)


def error_value_mask(
    field_mT: np.ndarray, lsb_mT: float = DEFAULT_LSB_MT, mode: ReadoutMode = "12bit"
) -> np.ndarray:
    """True where a reading (``(..., 3)`` in mT) is the sensor's error value on every axis.

    Within half a step on x and y; z is compared by magnitude because a driver that makes the
    frame right-handed (``negate_z``) turns the error code's z into +266.24 mT.
    """
    field_mT = np.asarray(field_mT, dtype=np.float64)
    err = error_value_mT(lsb_mT, mode)
    tol = error_value_tolerance_mT(lsb_mT)
    with np.errstate(invalid="ignore"):
        xy = (np.abs(field_mT[..., :2] - err) <= tol).all(axis=-1)
        z = np.abs(np.abs(field_mT[..., 2]) - abs(err)) <= tol
    return xy & z
