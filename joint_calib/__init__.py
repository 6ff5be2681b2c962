"""joint-calib: an absolute orientation sensor for a 3-DoF ball-and-socket joint.

This package holds what every stage shares: the rig description (:mod:`joint_calib.rig`),
rotation conventions (:mod:`joint_calib.rotations`), user-facing errors
(:mod:`joint_calib.errors`) and the ``joint-calib`` command line (:mod:`joint_calib.cli`).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("joint-calib")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
