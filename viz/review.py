"""Build one Rerun recording that reviews a log or a dataset (and optionally predictions on it).

:func:`build_review` reads the inputs, sends everything into a buffered
:class:`rerun.RecordingStream` through ``send_columns`` and picks the default layout;
:func:`save_review`, :func:`spawn_review` and :func:`serve_review` then hand the buffered
recording, with its layout, to a file, a native viewer or a browser.

:func:`write_review` is the file path without the buffer: the SDK encodes the recording into the
output's temporary sibling while it is built, so a long log's review never holds the whole
recording (as messages, then as bytes); and a log file is read and sent in windows of log time
(:class:`~joint_calib.collect.log_format.LogWindows`, :class:`~.log_view.WindowedLog`), so it
never holds the log's arrays either: one window's, and what the end needs (a few columns).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import socket
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from joint_calib.collect.log_format import (
    TOPIC_ESTIMATE_PREFIX,
    TOPIC_EVENTS,
    TOPIC_MAGNETIC,
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_MOVING,
    Log,
    LogWindows,
    Recovery,
    read_log,
)
from joint_calib.collect.log_format.reader import WINDOW_S
from joint_calib.errors import LogError, RigError, UserError
from joint_calib.files import atomic_output, output_path
from joint_calib.rig import Rig, load_rig

from .blueprint import Layout, default_blueprint
from .columns import FrameIndex, Sender
from .document import dataset_document, log_document, predictions_document
from .estimate_view import read_estimates, send_estimates
from .geometry import JointGeometry, geometry_from_rig
from .log_view import (
    VIEWED_TOPICS,
    Mounting,
    Orientation,
    WindowedLog,
    log_orientations,
    mounting_from_file,
    send_log,
    sim_mounting,
)

APPLICATION_ID = "joint-calib"

Progress = Callable[[str], None]


@dataclass
class Review:
    """A recording ready to be saved, spawned or served."""

    rec: rr.RecordingStream
    blueprint: rrb.Blueprint
    kind: str  # "log" | "dataset"
    source: Path
    rows: dict[str, int] = field(default_factory=dict)  # entity -> time-varying rows sent
    notes: list[str] = field(default_factory=list)  # what the views show, for the user
    timings: dict[str, float] = field(default_factory=dict)  # seconds per phase


@dataclass
class _Built:
    sender: Sender
    layout: Layout
    reference: (
        Orientation | None
    )  # the ball's orientation: the ground truth predictions are compared with
    euler: str
    geometry: JointGeometry


def _quiet(_: str) -> None:
    pass


def new_recording(recording_id: str | None = None) -> rr.RecordingStream:
    """A recording stream of this application (buffered until a sink is set)."""
    return rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or str(uuid.uuid4()))


def build_review(
    source: str | Path | Log | Any,
    *,
    predictions: str | Path | None = None,
    calibration: str | Path | None = None,
    rig_path: str | Path | None = None,
    recording_id: str | None = None,
    progress: Progress = _quiet,
    recording: rr.RecordingStream | None = None,
) -> Review:
    """Build the review recording of ``source``: an ``.mcap`` log or a dataset directory (a path),
    or an already loaded :class:`~joint_calib.collect.log_format.Log` /
    ``joint_calib.calibrate.dataset.Dataset``.

    ``predictions`` adds a prediction file's angles, error and a second ball. ``calibration`` (a
    JSON with ``mount_base_quat``/``mount_moving_quat``) maps a real log's relative tracker
    orientation to joint angles. ``rig_path`` overrides the rig the source carries (geometry,
    Euler convention). ``recording`` is a stream to send into (one with its sink already set);
    by default a new, buffered one. Raises :class:`UserError` subclasses for bad input.
    """
    rec = recording if recording is not None else new_recording(recording_id)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    loaded: Any = source
    if isinstance(source, str | Path):
        path = Path(source)
        if path.is_dir():
            from joint_calib.calibrate.dataset import load_dataset

            progress(f"reading dataset {path}")
            loaded = load_dataset(path)
        else:
            progress(f"reading log {path}")
            loaded = read_log(path, topics=VIEWED_TOPICS)
    timings["read"] = time.perf_counter() - t0
    if isinstance(loaded, Log):
        kind, source = "log", loaded.path
        built = _build_log(
            rec, loaded, calibration=calibration, rig_path=rig_path, progress=progress
        )
    else:
        kind, source = "dataset", Path(loaded.path)
        built = _build_dataset(rec, loaded, rig_path=rig_path, progress=progress)
    layout, reference = built.layout, built.reference
    if predictions is not None:
        t1 = time.perf_counter()
        progress(f"reading predictions {predictions}")
        layout = _add_predictions(built, Path(predictions))
        timings["predictions"] = time.perf_counter() - t1
    timings["send"] = time.perf_counter() - t0 - timings["read"] - timings.get("predictions", 0.0)
    notes = [
        f"ball orientation: {reference.label}"
        if reference
        else "no ground truth: the ball is not drawn"
    ]
    if isinstance(loaded, Log) and not loaded.recovery.intact:
        notes.append(f"log is not whole, showing what was read: {loaded.recovery.describe()}")
    return Review(
        rec, default_blueprint(layout), kind, source, dict(built.sender.rows), notes, timings
    )


def _resolve_rig(
    carried: Callable[[], Rig], rig_path: str | Path | None, what: str
) -> tuple[Rig | None, str]:
    if rig_path is not None:
        return load_rig(rig_path), f"--rig {rig_path}"
    try:
        return carried(), what
    except (LogError, RigError, UserError):
        return None, "none"


def _log_frames(log: Log, rig_path: Any, calibration: Any) -> tuple[Any, str, Any, Mounting | None]:
    """A log's rig (the given one, its metadata's, else the default), its geometry, and the
    mounting its trackers are read through (the calibration's, else the simulator's)."""
    rig, rig_source = _resolve_rig(lambda: log.rig, rig_path, "the log's rig metadata")
    if rig is None:
        rig, rig_source = load_rig(None), "the default rig (the log carries no rig metadata)"
    geometry = geometry_from_rig(rig, source=f"rig from {rig_source}")
    mounting: Mounting | None = (
        mounting_from_file(calibration) if calibration is not None else sim_mounting(log)
    )
    return rig, rig_source, geometry, mounting


def _build_log(
    rec: rr.RecordingStream, log: Log, *, calibration: Any, rig_path: Any, progress: Progress
) -> _Built:
    rig, rig_source, geometry, mounting = _log_frames(log, rig_path, calibration)
    orientations = log_orientations(log, rig.joint.euler, mounting)
    mag = log.streams.get(TOPIC_MAGNETIC)
    frames_ref = np.sort(mag.log_time_ns) if mag is not None else np.array([], np.int64)
    sender = Sender(rec, FrameIndex(frames_ref))
    starts = [int(s.log_time_ns[0]) for s in log.streams.values() if len(s)]
    rec.send_recording_name(log.path.name)
    if starts:
        rec.send_recording_start_time_nanos(min(starts))
    progress("sending streams to rerun")
    ranges = send_log(sender, log, rig=rig, geometry=geometry, orientations=orientations)
    estimates = read_estimates(log)  # a live session's published estimates, when it has them
    estimate_error = send_estimates(
        sender, estimates, geometry, orientations[0] if orientations else None
    )
    doc = log_document(
        log,
        rig=rig,
        rig_source=rig_source,
        shown=[o.label for o in orientations],
        geometry_source=geometry.source,
    )
    rec.log(
        "/metadata/session", rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN), static=True
    )
    sensor_count = (
        mag["field_mT"].shape[1] if mag is not None and len(mag) else rig.magnetic.sensor_count
    )
    layout = Layout(
        sensor_count=sensor_count,
        has_world=TOPIC_TRACKER_BASE in log.streams or TOPIC_TRACKER_MOVING in log.streams,
        has_events=TOPIC_EVENTS in log.streams,
        has_error=estimate_error,
        documents=("session",),
        sensor_ranges=tuple(ranges),
        title=log.path.name,
    )
    return _Built(
        sender, layout, orientations[0] if orientations else None, rig.joint.euler, geometry
    )


def _build_dataset(
    rec: rr.RecordingStream, ds: Any, *, rig_path: Any, progress: Progress
) -> _Built:
    from .dataset_view import dataset_orientation, ordered_frames, send_dataset

    rig, rig_source = _resolve_rig(lambda: ds.rig, rig_path, "the dataset's meta/info.json")
    geometry = geometry_from_rig(rig, source=f"rig from {rig_source}")
    euler = rig.joint.euler if rig is not None else ds.euler
    frames = ordered_frames(ds.frames)
    t = frames["time_ns"].to_numpy(np.int64)
    sender = Sender(rec, FrameIndex(t))
    rec.send_recording_name(ds.path.name)
    if len(t):
        rec.send_recording_start_time_nanos(int(t[0]))
    progress("sending rows to rerun")
    ranges = send_dataset(sender, frames, ds.sensor_count, geometry)
    doc = dataset_document(
        ds.info, path=str(ds.path), frames=frames, geometry_source=geometry.source, rig=rig
    )
    rec.log(
        "/metadata/dataset", rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN), static=True
    )
    layout = Layout(
        sensor_count=ds.sensor_count,
        documents=("dataset",),
        sensor_ranges=tuple(ranges),
        title=ds.path.name,
    )
    return _Built(sender, layout, dataset_orientation(frames), euler, geometry)


def check_overlap(pred_ns: np.ndarray, source_ns: np.ndarray, path: str, pred_source: str) -> None:
    """Predictions of another log would be drawn beside (and scored against) the wrong session:
    refuse them when their time span does not meet the reviewed source's."""
    if not len(pred_ns) or not len(source_ns):
        return
    if pred_ns.max() < source_ns.min() or pred_ns.min() > source_ns.max():
        raise UserError(
            f"predictions (of {pred_source}) span no time of the reviewed source; pass the "
            "predictions of this log or dataset",
            path=path,
        )


def _add_predictions(built: _Built, path: Path) -> Layout:
    import pandas as pd

    from joint_calib.train.predictions import read_predictions

    from .predictions_view import check_predictions, prediction_error, send_predictions

    df, meta = read_predictions(path)
    df = check_predictions(pd.DataFrame(df), str(path))
    check_overlap(
        df["time_ns"].to_numpy(np.int64),
        built.sender.frames.reference_ns,
        str(path),
        str(meta.get("source") or "?"),
    )
    error, error_source = prediction_error(
        df, euler=str(meta.get("euler") or built.euler), reference=built.reference
    )
    sender, layout = built.sender, built.layout
    send_predictions(sender, df, meta, built.geometry, error)
    doc = predictions_document(meta, df, path=str(path), error_deg=error, error_source=error_source)
    sender.rec.log(
        "/metadata/predictions", rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN), static=True
    )
    return Layout(
        sensor_count=layout.sensor_count,
        has_world=layout.has_world,
        has_events=layout.has_events,
        has_error=layout.has_error or error is not None or "pred_std" in df.columns,
        documents=(*layout.documents, "predictions"),
        sensor_ranges=layout.sensor_ranges,
        title=layout.title,
    )


# ---- sinks ---------------------------------------------------------------------------------


def check_save_path(out: str | Path, *, force: bool) -> Path:
    """Refuse a bad ``-o`` before any work: not ``.rrd``, exists without ``--force``, under a
    file, in a folder we cannot write (a missing folder is created)."""
    out = Path(out)
    if out.is_dir():
        raise UserError("-o: is a folder; give the recording's file name, e.g. OUT.rrd", path=out)
    if out.suffix != ".rrd":
        raise UserError("-o: output must end in .rrd (a Rerun recording)", path=out)
    return output_path(out, force=force, option="-o")


def save_review(review: Review, out: str | Path, *, force: bool = False) -> Path:
    """Write the recording and its default layout to ``out`` (an ``.rrd``), whole or not at all.

    The SDK's own file sink logs a full disk and then hangs; here the SDK encodes into memory
    (the recording is buffered there anyway) and this process writes the bytes, so a full disk
    or a read-only folder is one line and leaves no partial or temporary file, and an existing
    output survives any failure.
    """
    out = check_save_path(out, force=force)
    stream = rr.binary_stream(review.rec)  # the buffered recording moves into this sink
    review.rec.send_blueprint(review.blueprint, make_active=False, make_default=True)
    review.rec.flush()
    data = stream.read(flush=True) or b""
    review.rec.disconnect()  # ends the stream: its footer (chunk index) comes last
    data += stream.read(flush=True) or b""
    with atomic_output(out, force=force, option="-o") as tmp, open(tmp, "wb") as fh:
        write_all(fh, data)
    return out


def write_review(
    source: str | Path | Log | Any,
    out: str | Path,
    *,
    force: bool = False,
    predictions: str | Path | None = None,
    calibration: str | Path | None = None,
    rig_path: str | Path | None = None,
    recording_id: str | None = None,
    progress: Progress = _quiet,
    window_s: float = WINDOW_S,
) -> tuple[Review, Path]:
    """Build the review of ``source`` straight into ``out`` (an ``.rrd``), whole or not at all.

    The SDK encodes each stream as it is sent, into the output's temporary sibling, so memory
    holds the log's arrays and what is being encoded, never the whole recording
    (:func:`build_review` + :func:`save_review` hold it twice: as messages, then as bytes). The
    output lock is taken before any work, so a second writer of ``out`` is refused at once. A
    failure at any point (bad input, a full disk, Ctrl-C) removes the temporary file and leaves
    an existing ``out`` as it was.

    A log file is read and sent in windows of ``window_s`` seconds of log time
    (:class:`~joint_calib.collect.log_format.LogWindows`), so memory holds one window's arrays,
    not the log's.
    """
    out = check_save_path(out, force=force)
    rec = new_recording(recording_id)
    with atomic_output(out, force=force, option="-o") as tmp, open(tmp, "wb") as fh:
        sink = _PipeSink(rec, fh)
        try:
            windows = _log_windows(source, predictions, window_s)
            if windows is not None:
                with windows:
                    review = _review_log_windows(
                        rec, windows, calibration=calibration, rig_path=rig_path, progress=progress
                    )
            else:
                review = build_review(
                    source,
                    predictions=predictions,
                    calibration=calibration,
                    rig_path=rig_path,
                    progress=progress,
                    recording=rec,
                )
            rec.send_blueprint(review.blueprint, make_active=False, make_default=True)
        except BaseException:
            sink.close(raise_errors=False)
            raise
        sink.close()
    return review, out


def _log_windows(
    source: str | Path | Log | Any, predictions: str | Path | None, window_s: float
) -> LogWindows | None:
    """The log ``source`` read in time windows, where its review can be sent that way: a log
    file with a summary that indexes its chunks and metadata, no predictions and no published
    estimates (both are compared with the whole ground truth). Else None: read whole."""
    if predictions is not None or not isinstance(source, str | Path) or Path(source).is_dir():
        return None
    windows = LogWindows(source, topics=VIEWED_TOPICS, window_s=window_s)
    if not windows.windowed or any(
        t.startswith(TOPIC_ESTIMATE_PREFIX) for t in windows.channel_schemas
    ):
        windows.close()
        return None
    return windows


def _review_log_windows(
    rec: rr.RecordingStream,
    windows: LogWindows,
    *,
    calibration: Any,
    rig_path: Any,
    progress: Progress,
) -> Review:
    """:func:`build_review` of a log read window by window (:class:`WindowedLog`): each window
    is sent, then freed; the session page and the layout come at the end."""
    t0 = time.perf_counter()
    head = Log(
        windows.path,
        {},
        windows.metadata,
        {},
        Recovery(complete=True, bytes_total=windows.size, bytes_read=0),
        windows.channel_schemas,
    )
    rig, rig_source, geometry, mounting = _log_frames(head, rig_path, calibration)
    sender = Sender(rec, FrameIndex(np.zeros(0, np.int64)))
    streamer = WindowedLog(
        sender, rig=rig, geometry=geometry, mounting=mounting, counts=windows.message_counts
    )
    rec.send_recording_name(windows.path.name)
    progress(f"reading log {windows.path} and sending it to rerun, window by window")
    for window in windows:
        streamer.send(window.streams)
        del window
    ranges, kept = streamer.finish()
    assert windows.log is not None
    log = dataclasses.replace(windows.log, streams=kept)
    doc = log_document(
        log,
        rig=rig,
        rig_source=rig_source,
        shown=streamer.orientation_labels,
        geometry_source=geometry.source,
    )
    rec.log(
        "/metadata/session", rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN), static=True
    )
    sensor_count = (
        streamer.sensor_count if streamer.sensor_count is not None else rig.magnetic.sensor_count
    )
    layout = Layout(
        sensor_count=sensor_count,
        has_world=TOPIC_TRACKER_BASE in kept or TOPIC_TRACKER_MOVING in kept,
        has_events=TOPIC_EVENTS in kept,
        has_error=False,  # no published estimates: those logs are read whole
        documents=("session",),
        sensor_ranges=tuple(ranges),
        title=windows.path.name,
    )
    labels = streamer.orientation_labels
    notes = [
        f"ball orientation: {labels[0]}" if labels else "no ground truth: the ball is not drawn"
    ]
    if not log.recovery.intact:
        notes.append(f"log is not whole, showing what was read: {log.recovery.describe()}")
    timings = {"read+send": time.perf_counter() - t0}
    return Review(
        rec, default_blueprint(layout), "log", windows.path, dict(sender.rows), notes, timings
    )


class _PipeSink:
    """The SDK's file sink, writing into a pipe that this process drains into ``fh``.

    The SDK's own sink on a regular file reports a failed write (a full disk) only as log lines
    on stderr and a failed flush; through a pipe, every write to the output is this process's,
    so a full disk is an ``OSError`` here (one line upstream) and the SDK never sees it: the
    pipe is drained to its end whatever happens, so the SDK's writer never blocks on it.
    """

    def __init__(self, rec: rr.RecordingStream, fh: BinaryIO) -> None:
        self.rec, self.fh = rec, fh
        self.error: OSError | None = None
        self._dir = tempfile.mkdtemp(prefix="joint-calib-viz-")
        self._fifo = os.path.join(self._dir, "recording.rrd")
        os.mkfifo(self._fifo, 0o600)
        self._thread = threading.Thread(target=self._pump, name="rrd-writer", daemon=True)
        self._thread.start()
        rec.save(self._fifo)  # opens the pipe's write end; the footer comes on disconnect

    def _pump(self) -> None:
        with open(self._fifo, "rb") as pipe:
            while chunk := pipe.read(1 << 20):
                if self.error is None:
                    try:
                        write_all(self.fh, chunk)
                    except OSError as exc:  # keep draining: a blocked SDK writer would hang
                        self.error = exc

    def close(self, *, raise_errors: bool = True) -> None:
        """End the stream (its footer), wait until the pipe is drained, remove the pipe."""
        self.rec.disconnect()
        self._thread.join()
        shutil.rmtree(self._dir, ignore_errors=True)
        if raise_errors and self.error is not None:
            raise self.error


def write_all(fh: Any, data: bytes) -> None:
    """Write ``data`` in slices (one seam where tests put a full disk)."""
    view = memoryview(data)
    for start in range(0, len(view), 1 << 22):
        fh.write(view[start : start + (1 << 22)])


def has_display() -> bool:
    """Whether a native viewer window can open here."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def spawn_review(review: Review, *, port: int = 9876) -> None:
    """Open the native Rerun viewer and stream the recording into it."""
    if not has_display():
        raise UserError(
            "no display ($DISPLAY and $WAYLAND_DISPLAY are unset); "
            "use --serve to view in a browser or -o OUT.rrd"
        )
    try:
        review.rec.spawn(port=port, default_blueprint=review.blueprint)
    except Exception as exc:  # noqa: BLE001 - the SDK raises plain RuntimeError/OSError variants
        raise UserError(
            f"cannot start the Rerun viewer ({exc}); "
            "use -o OUT.rrd and open it with `rerun OUT.rrd`"
        ) from None
    review.rec.flush()


def port_is_free(port: int) -> bool:
    """Whether a TCP server can listen on ``port`` (the SDK only logs a failed bind)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


@dataclass(frozen=True)
class Served:
    grpc_url: str
    web_url: str


def serve_review(
    review: Review,
    *,
    host: str,
    grpc_port: int = 9876,
    web_port: int = 9877,
    open_browser: bool = False,
) -> Served:
    """Serve the recording over gRPC and a web viewer over HTTP; returns the URLs to open.

    The gRPC server keeps the whole recording in memory so browsers that connect later get all of
    it; it runs as long as this process does.
    """
    for port, what in ((grpc_port, "--grpc-port"), (web_port, "--web-port")):
        if not port_is_free(port):
            raise UserError(
                f"port {port} is already in use (another viewer or server?); "
                f"choose another with {what}"
            )
    try:
        url = review.rec.serve_grpc(
            grpc_port=grpc_port,
            default_blueprint=review.blueprint,
            server_memory_limit="50%",
            cors_allow_origin=[f"http://*:{web_port}", f"https://*:{web_port}"],
        )
        grpc_url = (
            url.replace("127.0.0.1", host).replace("localhost", host).replace("0.0.0.0", host)
        )
        rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=grpc_url)
    except Exception as exc:  # noqa: BLE001 - port in use and friends
        raise UserError(
            f"cannot serve the recording ({exc}); choose other ports with --grpc-port/--web-port"
        ) from None
    review.rec.flush()
    return Served(grpc_url, f"http://{host}:{web_port}/?url={quote(grpc_url, safe='')}")
