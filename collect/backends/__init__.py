"""Hardware backends of the device layer: what runs on the robot.

========================== =========================================== ==========================
rig key                    class                                       module
========================== =========================================== ==========================
trackers.source="openvr"   :class:`OpenVRTrackerSource`                ``openvr_trackers``
magnetic.source=           :class:`TLE493DMagneticSource`              ``tle493d``
"tle493d-i2c"
magnetic.source=           :class:`RosbridgeMagneticSource`            ``rosbridge``
"rosbridge"
robot.sink="rosbridge"     :class:`RosbridgeRobotSink`                 ``rosbridge``
========================== =========================================== ==========================

Each backend talks to its hardware through one narrow seam that tests replace with an honest
fake: ``openvr_trackers.vr_init`` (returns the IVRSystem object), ``tle493d.open_bus`` (the
``smbus2.SMBus`` constructor) and, for rosbridge, simply the websocket URL in the rig. Modules
are imported lazily so a simulated rig never loads openvr, smbus2 or roslibpy.
"""

from __future__ import annotations
