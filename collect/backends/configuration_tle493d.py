"""``[magnetic.i2c]``: the config of the ``tle493d-i2c`` magnetic source (:mod:`.tle493d`).

TLE493D-W2B6 Hall sensors on a Linux I2C bus, each on its own channel of a TCA9546A (4 channels)
or TCA9548A (8 channels) switch, because the robot's sensors all answer at the same address.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from joint_calib.rig import MAX_SENSORS, TableModel

from .configs import BackendConfig, rig_field

TLE493D_W2B6_ADDRESSES = {0x35: "A0", 0x22: "A1", 0x78: "A2", 0x44: "A3"}
"""7-bit I2C addresses of the W2B6's address variants A0..A3 (TLE493D-W2B6 user manual, IICadr)."""
SWITCH_CHANNELS = {"tca9546a": 4, "tca9548a": 8}
"""Channels of each I2C switch (TI TCA9546A / TCA9548A data sheets)."""
I2C_CLOCK_HZ = 400_000
"""Fast-mode I2C, as the robot's buses run."""
READ_BYTES = {"12bit": 7, "8bit": 3}
"""Bytes a poll reads per readout mode (1-byte read protocol, from register 0x00): 12 bits read
0x00..0x06 (MSBs, temperature, LSB nibbles, diagnosis), the 8-bit fast read only the MSB
registers Bx[11:4], By[11:4], Bz[11:4] at 0x00..0x02 (TLE493D-W2B6 user manual)."""
_CLOCKS_PER_BYTE = 9  # 8 data bits and the acknowledge


def poll_clocks(readout_mode: str) -> int:
    """I2C clocks one sensor costs per poll: selecting its switch channel (address + control
    byte) and the read itself (address + data bytes)."""
    return _CLOCKS_PER_BYTE * (2 + 1 + READ_BYTES[readout_mode])


def max_rate_hz(readout_mode: str, sensors: int) -> float:
    """The highest poll rate the bus allows for ``sensors`` in a readout mode (bus time only:
    every sensor read in turn, then the switch deselected)."""
    clocks = sensors * poll_clocks(readout_mode) + _CLOCKS_PER_BYTE * 2
    return I2C_CLOCK_HZ / clocks


class I2CSensorConfig(TableModel):
    """One Hall sensor behind the I2C switch (one ``[[magnetic.i2c.sensors]]`` entry)."""

    channel: int = Field(
        ge=0, le=7, description="switch channel (0..3 on a TCA9546A, 0..7 on a TCA9548A)"
    )
    address: int = Field(0x35, ge=0x03, le=0x77, description="7-bit I2C address (W2B6-A0: 0x35)")


class TLE493DConfig(BackendConfig):
    """``[magnetic.i2c]``, plus the ``[magnetic]`` keys the driver reads."""

    kind = "magnetic"
    name = "tle493d-i2c"
    device = ".tle493d:TLE493DMagneticSource"
    table = "i2c"
    table_keys = "bus, switch_address, [[magnetic.i2c.sensors]]"
    summary = "TLE493D-W2B6 sensors on a Linux I2C bus, one per channel of a TCA954x switch"

    # from [magnetic]
    sensor_ids: tuple[int, ...] = rig_field(lambda rig: tuple(rig.magnetic.sensor_ids))
    rate_hz: float = rig_field(lambda rig: rig.magnetic.rate_hz)
    negate_z: bool = rig_field(lambda rig: rig.magnetic.negate_z)
    lsb_mT: float = rig_field(lambda rig: rig.magnetic.lsb_mT)
    range_mT: float = rig_field(lambda rig: rig.magnetic.range_mT)
    readout_mode: Literal["12bit", "8bit"] = rig_field(lambda rig: rig.magnetic.readout_mode)

    # [magnetic.i2c]
    bus: Annotated[int, Field(ge=0, le=1023)] | Annotated[str, Field(min_length=1)] = Field(
        1, description="bus number (/dev/i2c-N) or device path"
    )
    switch: Literal["tca9546a", "tca9548a"] = Field("tca9546a", description="the I2C switch")
    switch_address: int = Field(0x70, ge=0x70, le=0x77, description="7-bit address of the switch")
    variant: Literal["W2B6"] = Field(
        "W2B6", description="TLE493D type (the gen-1 A1B6 is not supported yet)"
    )
    sensors: list[I2CSensorConfig] = Field(
        min_length=1,
        max_length=MAX_SENSORS,
        description="one entry per magnetic.sensor_ids entry, same order",
    )
    reset_after: int = Field(
        5, ge=1, le=10_000, description="consecutive bad readings before the driver resets a sensor"
    )
    check_parity: bool = Field(
        True, description="flag readings whose bus parity / diagnosis bits are wrong"
    )

    @property
    def channels(self) -> int:
        return SWITCH_CHANNELS[self.switch]

    @model_validator(mode="after")
    def _channels(self) -> TLE493DConfig:
        n_channels = self.channels
        valid = TLE493D_W2B6_ADDRESSES
        seen: set[tuple[int, int]] = set()
        for k, s in enumerate(self.sensors):
            if s.channel >= n_channels:
                raise ValueError(
                    f"magnetic.i2c.sensors[{k}].channel {s.channel}: "
                    f"a {self.switch} has channels 0..{n_channels - 1}"
                )
            if s.address not in valid:
                names = ", ".join(f"{a:#04x} ({n})" for a, n in valid.items())
                raise ValueError(
                    f"magnetic.i2c.sensors[{k}].address {s.address:#04x} is not a "
                    f"TLE493D-{self.variant} address; expected one of {names}"
                )
            if s.address == self.switch_address:
                raise ValueError(
                    f"magnetic.i2c.sensors[{k}].address {s.address:#04x} collides with "
                    "switch_address"
                )
            if (s.channel, s.address) in seen:
                raise ValueError(
                    f"magnetic.i2c.sensors[{k}]: channel {s.channel} address {s.address:#04x} "
                    "is listed twice"
                )
            seen.add((s.channel, s.address))
        limit = max_rate_hz(self.readout_mode, len(self.sensors))
        if self.rate_hz > limit:
            raise ValueError(
                f"magnetic.rate_hz {self.rate_hz:g}: {len(self.sensors)} sensors read in "
                f"{self.readout_mode} mode on a {I2C_CLOCK_HZ // 1000} kHz bus allow at most "
                f"{limit:.0f} Hz; lower the rate"
                + (
                    ' or use readout_mode = "8bit" (the fast read)'
                    if self.readout_mode == "12bit"
                    else ""
                )
            )
        if len(self.sensors) != len(self.sensor_ids):
            raise ValueError(
                f"magnetic.sensor_ids lists {len(self.sensor_ids)} sensors but "
                f"[[magnetic.i2c.sensors]] has {len(self.sensors)}; expected one entry per "
                "sensor id, same order"
            )
        return self
