"""A live session streamed to a Rerun viewer as it runs (``joint-calib estimate --serve/--spawn``).

Per joint, on ``log_time`` (the host receive time of each reading):

============================ ====================================================================
/live/<joint>/q{i}/estimated the published angles (deg); gaps while invalid
/live/<joint>/q{i}/truth     the simulator's true angles (simulated rigs)
/live/<joint>/error_deg      geodesic error against the truth, where there is one
/live/<joint>/state          ok · degraded · stale · flagged
/live/<joint>/field/s{k}     |B| per sensor (mT)
============================ ====================================================================

The joints' threads only append to buffers; the session's main thread sends them as columns
twice a second (:meth:`LiveViewer.flush`), so the viewer never slows an estimate down.
"""

from __future__ import annotations

import math
import socket
import threading
import uuid
from typing import Any, Protocol
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from joint_calib.collect.log_format import MagneticBatch
from joint_calib.errors import UserError
from joint_calib.rig import Rig

from .review import APPLICATION_ID, has_display, port_is_free

TIMELINE = "log_time"


class Estimate(Protocol):
    """What the viewer reads of a published estimate (``joint_calib.live.loop.LiveEstimate``):
    described here, so that viz reads the live session without importing it."""

    joint: str
    receive_ns: int
    q: np.ndarray | None
    status: str
    error_deg: float


def _blueprint(joints: list[tuple[str, Rig]]) -> rrb.Blueprint:
    columns = []
    for name, _ in joints:
        views: list[rrb.View] = [
            rrb.TimeSeriesView(origin=f"/live/{name}/q{i}", name=f"{name} q{i} (deg)")
            for i in range(3)
        ]
        views.append(rrb.TimeSeriesView(origin=f"/live/{name}/error_deg", name="error (deg)"))
        views.append(rrb.TimeSeriesView(origin=f"/live/{name}/field", name="|B| (mT)"))
        views.append(rrb.StateTimelineView(origin=f"/live/{name}/state", name="state"))
        columns.append(rrb.Vertical(*views))
    return rrb.Blueprint(
        rrb.Horizontal(*columns),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE),
        collapse_panels=False,
    )


class LiveViewer:
    def __init__(
        self,
        joints: list[tuple[str, Rig]],
        *,
        mode: str,
        host: str | None = None,
        grpc_port: int = 9876,
        web_port: int = 9877,
    ):
        self.joints = [name for name, _ in joints]
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid4()))
        self.rec.send_recording_name("joint-calib estimate")
        blueprint = _blueprint(joints)
        self.urls: list[str] = []
        if mode == "spawn":
            if not has_display():
                raise UserError(
                    "--spawn: no display ($DISPLAY and $WAYLAND_DISPLAY are unset); use --serve "
                    "to view in a browser"
                )
            try:
                self.rec.spawn(port=grpc_port, default_blueprint=blueprint)
            except Exception as exc:  # noqa: BLE001 - the SDK raises plain RuntimeError variants
                raise UserError(f"--spawn: cannot start the Rerun viewer ({exc})") from None
        else:
            for port, what in ((grpc_port, "--grpc-port"), (web_port, "--web-port")):
                if not port_is_free(port):
                    raise UserError(
                        f"{what}: port {port} is already in use; choose another with {what}"
                    )
            host = host or socket.gethostname()
            url = self.rec.serve_grpc(
                grpc_port=grpc_port,
                default_blueprint=blueprint,
                server_memory_limit="25%",
                cors_allow_origin=[f"http://*:{web_port}", f"https://*:{web_port}"],
            )
            grpc_url = url.replace("127.0.0.1", host).replace("0.0.0.0", host)
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc_url)
            self.urls = [
                f"open http://{host}:{web_port}/?url={quote(grpc_url, safe='')}",
                f"native viewer: rerun {grpc_url}",
            ]
        for name, _ in joints:
            for i in range(3):
                self.rec.log(
                    f"/live/{name}/q{i}/estimated",
                    rr.SeriesLines(names=[f"q{i} estimated"], colors=[(255, 200, 40)]),
                    static=True,
                )
                self.rec.log(
                    f"/live/{name}/q{i}/truth",
                    rr.SeriesLines(names=[f"q{i} truth"], colors=[(80, 200, 80)]),
                    static=True,
                )
        self._lock = threading.Lock()
        self._est: dict[str, list[tuple[int, Any, str, float]]] = {j: [] for j in self.joints}
        self._mag: dict[str, list[MagneticBatch]] = {j: [] for j in self.joints}

    # -- from the joints' threads: append only
    def add(self, joint: str, item: Any) -> None:
        if isinstance(item, MagneticBatch) and len(item):
            with self._lock:
                self._mag[joint].append(item)

    def add_estimate(self, est: Estimate) -> None:
        with self._lock:
            self._est[est.joint].append((est.receive_ns, est.q, est.status, est.error_deg))

    # -- from the main thread
    def flush(self) -> None:
        with self._lock:
            est, self._est = self._est, {j: [] for j in self.joints}
            mag, self._mag = self._mag, {j: [] for j in self.joints}
        for joint in self.joints:
            self._send_estimates(joint, est[joint])
            self._send_readings(joint, mag[joint])

    def _index(self, t_ns: np.ndarray) -> list[rr.TimeColumn]:
        return [
            rr.TimeColumn(TIMELINE, timestamp=np.asarray(t_ns, np.int64).view("datetime64[ns]"))
        ]

    def _send_estimates(self, joint: str, rows: list[tuple[int, Any, str, float]]) -> None:
        if not rows:
            return
        t = np.array([r[0] for r in rows], np.int64)
        q = np.array([r[1] if r[1] is not None else [math.nan] * 3 for r in rows], float)
        for i in range(3):
            self.rec.send_columns(
                f"/live/{joint}/q{i}/estimated",
                indexes=self._index(t),
                columns=rr.Scalars.columns(scalars=np.degrees(q[:, i])),
            )
        err = np.array([r[3] for r in rows], float)
        if np.isfinite(err).any():
            self.rec.send_columns(
                f"/live/{joint}/error_deg",
                indexes=self._index(t),
                columns=rr.Scalars.columns(scalars=err),
            )
        states = np.array([r[2] for r in rows]).astype(str)
        self.rec.send_columns(
            f"/live/{joint}/state",
            indexes=self._index(t),
            columns=rr.StateChange.columns(state=states),
        )

    def _send_readings(self, joint: str, batches: list[MagneticBatch]) -> None:
        if not batches:
            return
        t = np.concatenate([b.log_time_ns for b in batches])
        b_abs = np.linalg.norm(np.concatenate([b.field_mT for b in batches]).astype(float), axis=-1)
        for k in range(b_abs.shape[1]):
            self.rec.send_columns(
                f"/live/{joint}/field/s{k}",
                indexes=self._index(t),
                columns=rr.Scalars.columns(scalars=b_abs[:, k]),
            )
        truths = [b.truth for b in batches if b.truth is not None and len(b.truth)]
        if truths:
            tt = np.concatenate([x.log_time_ns for x in truths])
            tq = np.degrees(np.concatenate([x.q for x in truths]))
            for i in range(3):
                self.rec.send_columns(
                    f"/live/{joint}/q{i}/truth",
                    indexes=self._index(tt),
                    columns=rr.Scalars.columns(scalars=tq[:, i]),
                )

    def close(self) -> None:
        self.flush()
        self.rec.flush()
