"""joint-calib: an absolute orientation sensor for a 3-DoF ball-and-socket joint.

This package holds what every stage shares: the rig description (:mod:`joint_calib.rig`),
rotation conventions (:mod:`joint_calib.rotations`), user-facing errors
(:mod:`joint_calib.errors`) and the ``joint-calib`` command line (:mod:`joint_calib.cli`).
"""

# The one place the version is written (pyproject.toml reads it from here); no
# importlib.metadata at start-up, which costs every command tens of milliseconds.
__version__ = "0.1.0"

__all__ = ["__version__"]
