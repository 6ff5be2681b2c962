"""Test helpers: the sample recordings and the two ways of running ``joint-calib``.

``run_cli`` starts a subprocess exactly as a user would; ``cli`` calls the same entry point
(``joint_calib.cli.main``, with its one-line error handling and exit codes) in this process, which
is much faster. Tests import these from here, never from ``conftest``.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
RECORDINGS = REPO / "recordings"


def run_cli(
    *args: object, timeout: float = 300, cwd: Path | None = None
) -> subprocess.CompletedProcess:
    """Run ``joint-calib`` in a subprocess exactly as a user would (exit code, stdout, stderr)."""
    return subprocess.run(
        [sys.executable, "-m", "joint_calib", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )


def start_cli(*args: object, cwd: Path | None = REPO) -> subprocess.Popen:
    """Start ``joint-calib ARGS`` as a user would, its stdout and stderr piped (text), for tests
    that talk to it or signal it while it runs."""
    return subprocess.Popen(
        [sys.executable, "-m", "joint_calib", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=cwd,
    )


@dataclass
class CliResult:
    code: int
    out: str
    err: str

    @property
    def error_line(self) -> str:
        """The one ``error: …`` line a failed command prints (asserts it is one line, and last)."""
        lines = [ln for ln in self.err.splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.startswith("error: ")]
        assert len(errors) == 1 and lines[-1] == errors[0], self.err
        return errors[0]


def cli(capsys: pytest.CaptureFixture[str], *args: object) -> CliResult:
    """``joint-calib ARGS`` in this process through the real entry point; output from capsys."""
    from joint_calib.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return CliResult(int(exit_.value.code or 0), out, err)


def assert_same_session_data(a: Path, b: Path, hint: str = "", *, float_tol: float = 0.0) -> None:
    """Two logs of the same rig and seed hold the same data, bit for bit: every stream, every
    column, times counted from each session's start (a session starts at the wall clock).
    ``float_tol`` > 0 lets float columns differ by that much, relative and absolute: for logs
    written on another CPU, whose SIMD width can change a sum's last bit."""
    import json

    import numpy as np

    from joint_calib.collect.log_format import read_log

    la, lb = read_log(a), read_log(b)
    t0a, t0b = (int(x.metadata["session"]["start_time_ns"]) for x in (la, lb))
    assert {t: len(s) for t, s in la.streams.items()} == {
        t: len(s) for t, s in lb.streams.items()
    }, hint
    for topic, sa in la.streams.items():
        sb = lb.streams[topic]
        np.testing.assert_array_equal(sa.log_time_ns - t0a, sb.log_time_ns - t0b, f"{topic} {hint}")
        np.testing.assert_array_equal(
            sa.publish_time_ns - t0a, sb.publish_time_ns - t0b, f"{topic} {hint}"
        )
        assert set(sa.columns) == set(sb.columns), topic
        for key, x in sa.columns.items():
            y = sb.columns[key]
            if key.endswith("time_ns"):
                x, y = x - t0a, y - t0b
            if x.dtype == object:
                assert list(x) == list(y), f"{topic} {key} {hint}"
            elif float_tol > 0 and x.dtype.kind == "f":
                np.testing.assert_allclose(
                    x, y, rtol=float_tol, atol=float_tol, err_msg=f"{topic} {key} {hint}"
                )
            else:
                np.testing.assert_array_equal(x, y, f"{topic} {key} {hint}")
    truth_a, truth_b = (
        {k: v for k, v in json.loads(x.metadata["sim_truth"]["json"]).items() if k != "start_ns"}
        for x in (la, lb)
    )
    if float_tol > 0:
        assert _close(truth_a, truth_b, float_tol), hint
    else:
        assert truth_a == truth_b, hint


def _close(a: object, b: object, tol: float) -> bool:
    """JSON values equal, floats to ``tol`` (relative and absolute)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], tol) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y, tol) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        import math

        return (
            isinstance(a, int | float)
            and isinstance(b, int | float)
            and math.isclose(a, b, rel_tol=tol, abs_tol=tol)
        )
    return a == b


def magpylib_objects_field_mT(rig, joint):
    """magpylib's object interface: the magnets on a path of the joint's poses (a ``Rotation`` of
    length N), the sensors static, summed over the magnets: ``(N, S, 3)`` mT, the reference the
    functional field path is held to."""
    import magpylib as magpy
    import numpy as np
    from scipy.spatial.transform import Rotation

    sim = rig.sim
    magnets = [
        magpy.magnet.Cuboid(polarization=m.polarization_T, dimension=m.dimension_m)
        for m in sim.magnets
    ]
    sensors = [
        magpy.Sensor(
            position=s.position_m,
            orientation=Rotation.from_euler("xyz", s.orientation_deg, degrees=True),
        )
        for s in sim.sensors
    ]
    for cube, m in zip(magnets, sim.magnets, strict=True):
        cube.position = joint.apply(np.array(m.position_m, dtype=float))
        cube.orientation = joint * Rotation.from_euler("xyz", m.orientation_deg, degrees=True)
    b = magpy.getB(magnets, sensors, sumup=True)
    return np.asarray(b, dtype=float).reshape(len(joint), len(sensors), 3) * 1e3


def _huge(v: np.ndarray) -> np.ndarray:
    if v.dtype != np.float32 or not np.abs(v).max() > 0:
        return v
    return (v / np.abs(v).max() * np.float32(3e38)).astype(np.float32)


def overflowing_model(src: Path, dst: Path) -> Path:
    """The model with its weights scaled past float32, signed again as if trained so."""
    from safetensors.numpy import load_file, save_file

    from joint_calib.train import model_dir as md

    shutil.copytree(src, dst)
    state = load_file(str(dst / "model.safetensors"))
    # finite weights (the loader's own check passes) that overflow float32 in the first sum
    state = {k: _huge(v) if not k.startswith("pre.") else v for k, v in state.items()}
    save_file(state, str(dst / "model.safetensors"))
    c = json.loads((dst / "config.json").read_text())
    c["files"] = {name: md.sha256_file(dst / name) for name in md.FILES}
    c["weights_sha256"] = c["files"]["model.safetensors"]
    c["config_sha256"] = md.config_digest(c)
    (dst / "config.json").write_text(json.dumps(c, indent=2))
    return dst
