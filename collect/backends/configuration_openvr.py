"""The config of the ``openvr`` tracker source (:mod:`.openvr_trackers`): the ``[trackers]`` keys
it reads. OpenVR needs no table of its own: SteamVR finds the trackers by serial."""

from __future__ import annotations

from .configs import BackendConfig


class OpenVRConfig(BackendConfig):
    """Both Vive trackers' serials and the poll rate, from ``[trackers]``."""

    kind = "trackers"
    table = None
    shared = ("rate_hz", "base_serial", "moving_serial")
    summary = "HTC Vive trackers through SteamVR, found by serial"

    rate_hz: float
    base_serial: str
    moving_serial: str

    @property
    def serials(self) -> tuple[str, str]:
        return (self.base_serial, self.moving_serial)
