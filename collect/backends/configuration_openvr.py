"""The config of the ``openvr`` tracker source (:mod:`.openvr_trackers`): the ``[trackers]`` keys
it reads. OpenVR needs no table of its own: SteamVR finds the trackers by serial."""

from __future__ import annotations

from .configs import BackendConfig, rig_field


class OpenVRConfig(BackendConfig):
    """Both Vive trackers' serials and the poll rate, from ``[trackers]``."""

    kind = "trackers"
    name = "openvr"
    device = ".openvr_trackers:OpenVRTrackerSource"
    table = None
    summary = "HTC Vive trackers through SteamVR, found by serial"

    # from [trackers]
    rate_hz: float = rig_field(lambda rig: rig.trackers.rate_hz)
    base_serial: str = rig_field(lambda rig: rig.trackers.base_serial)
    moving_serial: str = rig_field(lambda rig: rig.trackers.moving_serial)

    @property
    def serials(self) -> tuple[str, str]:
        return (self.base_serial, self.moving_serial)
