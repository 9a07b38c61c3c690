"""Every Rerun call of reloc: the entity paths, the timelines, the blueprint, the logging of one frame, and
reloc.label's recording of a reconstruction (``record_reconstruction``).

Entity paths (3D data under ``world``, in the dataset's own coordinates and units):
  world                          ViewCoordinates: the axis closest to the training cameras' "up"
  world/camera                   Transform3D (the filtered pose; the raw one with --filter none) + Pinhole
  world/camera/image             the frame, JPEG-encoded (EncodedImage)
  world/ground_truth_camera      Transform3D + Pinhole of the true pose (sources with ground truth)
  world/camera/image/keypoints   Points2D: the frame's PnP inliers, coloured by source (map / projected / tracked)
  world/trajectory/raw           one line segment per frame (previous -> current position) ...
  world/trajectory/refined       ... PoseNet refined by the map (where refinement ran) ...
  world/trajectory/filtered      ... the 3D view shows all segments up to the time cursor,
  world/trajectory/ground_truth  so the file grows by a constant amount per frame
  world/train_cameras            Points3D: the training camera centres stored in the checkpoint (static)
  errors/position/raw|refined|filtered   Scalars, scene units (sources with ground truth)
  errors/rotation/raw|refined|filtered   Scalars, degrees
  refine/inliers/<source>        Scalars: PnP inliers of the frame, one series per pose source (refine.SOURCES)
  latency/<stage>                Scalars, milliseconds (stages of reloc.stream.timing.STAGES; live, "total"
                                 is from the frame's arrival to its pose)
  refine/map_fix_age             Scalars, milliseconds: how old the map answer under the refined pose is
  log                            TextLog: warnings (skipped frames, frames dropped for arriving late
                                 (live), filter restarts) and the summary
  log/map_failure                TextLog: why a frame's map localisation failed (refine.FAILURES)
Timelines: ``frame`` (the frame's number in its source) and ``video_time`` (the source's own clock).
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from reloc.datasets import Intrinsics
from reloc.errors import ConfigError, OutputError, free_bytes
from reloc.geometry import Pose, quat_to_rotmat, quat_wxyz_to_xyzw

APPLICATION_ID = "reloc"
TIMELINE_FRAME = "frame"
TIMELINE_TIME = "video_time"

WORLD = "world"
CAMERA = "world/camera"
IMAGE = "world/camera/image"
TRUTH_CAMERA = "world/ground_truth_camera"
TRAJECTORY = "world/trajectory"  # + /raw, /filtered, /ground_truth
TRAIN_CAMERAS = "world/train_cameras"
ERRORS = "errors"  # + /position/<kind>, /rotation/<kind>
LATENCY = "latency"  # + /<stage>
KEYPOINTS = "world/camera/image/keypoints"
INLIERS = "refine/inliers"  # + /<source>
MAP_FIX_AGE = "refine/map_fix_age"
MAP_FAILURE = "log/map_failure"  # under log: the warnings view shows it
LOG = "log"

KINDS = ("raw", "refined", "filtered", "ground_truth")
COLORS = {"raw": (230, 80, 60), "refined": (240, 170, 30), "filtered": (40, 140, 240),
          "ground_truth": (40, 180, 90)}
SOURCE_COLORS = {"map": (240, 170, 30), "projected": (40, 200, 200), "tracked": (200, 60, 220),
                 "posenet": (230, 80, 60)}
DEFAULT_HFOV_DEG = 60.0  # assumed horizontal field of view when neither source nor checkpoint has intrinsics
RECORD_SIZE = 640  # long side of the recorded images: larger frames are shrunk before JPEG encoding (faster, smaller)


@dataclass(frozen=True)
class Scene:
    """What the recording shows besides the stream: the map the model was trained on."""

    train_positions: np.ndarray | None = None
    train_quaternions: np.ndarray | None = None
    intrinsics: Intrinsics | None = None  # of the training images
    extent: float = 1.0  # diagonal of the training cameras' bounding box, scene units
    units: str = "units"


# ----------------------------------------------------------------------------- layout
def nearest_up_axis(train_quaternions: np.ndarray | None) -> tuple[int, float] | None:
    """(axis, sign) of the world axis closest to the mean 'up' (-y in OpenCV camera axes) of the training
    cameras; None without them."""
    if train_quaternions is None or len(train_quaternions) == 0:
        return None
    up = -np.mean([quat_to_rotmat(q)[:, 1] for q in train_quaternions], axis=0)
    axis = int(np.argmax(np.abs(up)))
    return axis, float(np.sign(up[axis]) or 1.0)


def up_axis(train_quaternions: np.ndarray | None) -> rr.ViewCoordinates:
    direction = nearest_up_axis(train_quaternions)
    if direction is None:
        return rr.ViewCoordinates.RIGHT_HAND_Y_DOWN  # an OpenCV-style world
    axis, sign = direction
    return getattr(rr.ViewCoordinates, f"RIGHT_HAND_{'XYZ'[axis]}_{'UP' if sign > 0 else 'DOWN'}")


def overview_eye(scene: Scene) -> rrb.EyeControls3D | None:
    """Look at the training cameras' centre from above and aside, far enough to see the whole map."""
    direction = nearest_up_axis(scene.train_quaternions)
    if direction is None or scene.train_positions is None or len(scene.train_positions) == 0:
        return None
    axis, sign = direction
    up = np.zeros(3)
    up[axis] = sign
    side = np.roll(up, 1) + 0.5 * np.roll(up, 2)  # any direction across the up axis
    centre = np.asarray(scene.train_positions).mean(axis=0)
    eye = centre + scene.extent * (0.9 * up + 0.5 * side)
    return rrb.EyeControls3D(position=eye, look_target=centre, eye_up=up)


def blueprint(scene: Scene, has_truth: bool, fps: float = 30.0, refine: bool = False) -> rrb.Blueprint:
    """3D view (trajectories, frusta, training cameras) beside the image, error and latency plots."""
    # All trajectory segments up to the time cursor, on either timeline (the camera itself stays latest-at).
    history = [rrb.VisibleTimeRange(t, start=rrb.TimeRangeBoundary.infinite(),
                                    end=rrb.TimeRangeBoundary.cursor_relative())
               for t in (TIMELINE_FRAME, TIMELINE_TIME)]
    view3d = rrb.Spatial3DView(name="3D: trajectories (PoseNet red, refined orange, filtered blue, truth green)",
                               origin=WORLD, contents=[f"+ {WORLD}/**", f"- {IMAGE}"], time_ranges=history,
                               eye_controls=overview_eye(scene))
    plots = [rrb.TimeSeriesView(name="latency per stage (ms)", origin=LATENCY)]
    if refine:
        plots = [rrb.TimeSeriesView(name="PnP inliers by pose source", origin=INLIERS),
                 rrb.TimeSeriesView(name="age of the map answer under the pose (ms)", origin=MAP_FIX_AGE)] + plots
    if has_truth:
        plots = [rrb.TimeSeriesView(name=f"position error ({scene.units})", origin=f"{ERRORS}/position"),
                 rrb.TimeSeriesView(name="rotation error (°)", origin=f"{ERRORS}/rotation")] + plots
    right = rrb.Vertical(
        rrb.Spatial2DView(name="camera image", origin=IMAGE),
        *plots,
        rrb.TextLogView(name="warnings", origin=LOG),
        row_shares=[3] + [2] * len(plots) + [1],
    )
    return rrb.Blueprint(rrb.Horizontal(view3d, right, column_shares=[3, 2]),
                         rrb.TimePanel(timeline=TIMELINE_FRAME, fps=fps, state="collapsed"), collapse_panels=True)


def jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def fit_long_side(rgb: np.ndarray, size: int) -> np.ndarray:
    """The image shrunk so that its long side is at most ``size`` pixels (0: unchanged)."""
    h, w = rgb.shape[:2]
    if size <= 0 or max(h, w) <= size:
        return rgb
    scale = size / max(h, w)
    return cv2.resize(rgb, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)


def image_intrinsics(intrinsics: Intrinsics | None, width: int, height: int) -> Intrinsics:
    """Intrinsics for an image of width x height: the given ones rescaled, or DEFAULT_HFOV_DEG."""
    if intrinsics is None:
        f = 0.5 * width / np.tan(np.radians(DEFAULT_HFOV_DEG) / 2)
        return Intrinsics(f, f, width / 2, height / 2, width, height)
    return intrinsics.scaled_to(width, height)


def pinhole(intrinsics: Intrinsics | None, width: int, height: int, plane_distance: float,
            color=None) -> rr.Pinhole:
    k = image_intrinsics(intrinsics, width, height)
    return rr.Pinhole(focal_length=[k.fx, k.fy], principal_point=[k.cx, k.cy], width=width, height=height,
                      camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=plane_distance, color=color)


def transform(pose: Pose) -> rr.Transform3D:
    return rr.Transform3D(translation=pose.position, quaternion=rr.Quaternion(xyzw=quat_wxyz_to_xyzw(pose.quaternion)))


# ----------------------------------------------------------------------------- the recorder
# Space a recording keeps free on its disk: Rerun writes about a second of logging at a time (flush_tick),
# so the stream stops while the file and its footer can still be completed.
MIN_FREE_BYTES = 2**20
FREE_SECONDS = 4  # ... or this many seconds of what the recording writes, if more


class RecordingWriteError(OutputError):
    """The recording cannot be written on (no space left, its folder removed); the message names the file."""


VIEWERS = ("spawn", "connect", "serve")  # the live viewers a recording can stream to, as rerun's flags name them


def live_sinks(viewer: str | None, url: str | None) -> list:
    """The sinks of a live viewer: a new viewer process (spawn), a running viewer (connect, at ``url``
    or Rerun's default local address) or a gRPC server with a web viewer opened on it (serve)."""
    if viewer == "spawn":
        rr.spawn(connect=False)
        return [rr.GrpcSink()]
    if viewer == "connect":
        return [rr.GrpcSink(url)]
    if viewer == "serve":
        server = rr.GrpcServerSink()
        rr.serve_web_viewer(connect_to=server.uri)
        return [server]
    return []


class Recorder:
    """Writes one recording to ``path`` (through a ``.partial`` file renamed on close) and/or a live viewer.

    ``close()`` flushes and finalises the file, so a stream stopped by Ctrl-C or an exception still leaves a
    complete recording of everything logged so far."""

    def __init__(self, path: str | Path | None, scene: Scene, has_truth: bool, viewer: str | None = None,
                 jpeg_quality: int = 75, record_size: int = RECORD_SIZE, name: str = "reloc",
                 fps: float = 30.0, refine: bool = False, url: str | None = None):
        """``viewer``: also stream live to a viewer (one of ``VIEWERS``: spawn a new one, connect to a
        running one at ``url`` (default Rerun's local address), or serve a web viewer).
        ``record_size``: long side (px) of the logged images; the pinhole is logged at that size.
        ``refine``: the stream is refined against a map (the blueprint gains the inliers plot)."""
        if path is None and viewer is None:
            raise ConfigError("a recording needs a file, a live viewer, or both")
        if viewer not in (None, *VIEWERS):
            raise ConfigError(f"unknown viewer {viewer!r}; expected one of {', '.join(VIEWERS)}")
        self.path = None if path is None else Path(path)
        self.scene = scene
        self.jpeg_quality = jpeg_quality
        self.record_size = record_size
        self._last: dict[str, np.ndarray] = {}
        self._pinhole_size: tuple[int, int] | None = None
        self._partial = None if self.path is None else self.path.with_name(self.path.name + ".partial")
        self._recent_bytes: list[int] = []  # image bytes of the last second of frames
        self._frames_per_second = max(1, round(fps))
        # Batch a second of logging per chunk: per-chunk overhead (~1.5 KB of schema) would otherwise
        # rival the images in size when frames come slowly.
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4(),
                                      batcher_config=rr.ChunkBatcherConfig(flush_tick=1.0))
        sinks = []
        if self._partial is not None:
            self._partial.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(self._partial))
        sinks += live_sinks(viewer, url)
        self.rec.set_sinks(*sinks, default_blueprint=blueprint(scene, has_truth, fps, refine))
        self.rec.send_recording_name(name)
        self._log_static(has_truth)

    def _log_static(self, has_truth: bool) -> None:
        s, log = self.scene, self.rec.log
        log(WORLD, up_axis(s.train_quaternions), static=True)
        if s.train_positions is not None and len(s.train_positions):
            log(TRAIN_CAMERAS, rr.Points3D(s.train_positions, radii=0.0015 * s.extent, colors=(170, 170, 170)),
                static=True)
        for kind in KINDS:
            # static style only: static strips would hide the per-frame segments logged on the timeline
            log(f"{TRAJECTORY}/{kind}",
                rr.LineStrips3D.from_fields(colors=COLORS[kind], radii=0.0015 * s.extent), static=True)
        for quantity in ("position", "rotation") if has_truth else ():
            for kind in ("raw", "refined", "filtered"):
                log(f"{ERRORS}/{quantity}/{kind}", rr.SeriesLines(colors=COLORS[kind], names=kind), static=True)
        for source, color in SOURCE_COLORS.items():
            log(f"{INLIERS}/{source}", rr.SeriesPoints(colors=color, names=source, marker_sizes=2.0), static=True)

    # ------------------------------------------------------------------ per frame
    def _set_time(self, frame_index: int, time_s: float) -> None:
        self.rec.set_time(TIMELINE_FRAME, sequence=frame_index)
        self.rec.set_time(TIMELINE_TIME, duration=time_s)

    def log_frame(self, frame_index: int, time_s: float, rgb: np.ndarray, raw: Pose, filtered: Pose | None,
                  truth: Pose | None, errors: dict[str, float], intrinsics: Intrinsics | None) -> None:
        """One processed frame: camera pose + image, trajectory segments, errors."""
        self._set_time(frame_index, time_s)
        log = self.rec.log
        self.check_output(frame_index)
        image = fit_long_side(rgb, self.record_size)
        h, w = image.shape[:2]
        if self._pinhole_size != (w, h):  # once, or when the frame size changes
            plane = 0.05 * self.scene.extent
            k = intrinsics or self.scene.intrinsics
            log(CAMERA, pinhole(k, w, h, plane))
            log(TRUTH_CAMERA, pinhole(k, w, h, plane, color=COLORS["ground_truth"]))
            self._pinhole_size = (w, h)
        log(CAMERA, transform(filtered or raw))
        encoded = jpeg(image, self.jpeg_quality)
        self._recent_bytes = [*self._recent_bytes[-self._frames_per_second + 1:], len(encoded)]
        log(IMAGE, rr.EncodedImage(contents=encoded, media_type="image/jpeg"))
        for kind, pose in {"raw": raw, "filtered": filtered, "ground_truth": truth}.items():
            if pose is not None:
                self._segment(kind, pose.position)
        if truth is not None:
            log(TRUTH_CAMERA, transform(truth))
        for key, value in errors.items():  # e.g. "position/raw"
            log(f"{ERRORS}/{key}", rr.Scalars(value))

    def log_refinement(self, frame_index: int, time_s: float, refined, frame_shape: tuple[int, ...]) -> None:
        """The refined pose's trajectory segment, its inlier count (one series per source) and its inlier
        keypoints on the camera image (scaled to the logged image's size)."""
        self._set_time(frame_index, time_s)
        self._segment("refined", refined.pose.position)
        self.rec.log(f"{INLIERS}/{refined.source}", rr.Scalars(refined.inliers))
        keypoints = np.zeros((0, 2)) if refined.keypoints is None else refined.keypoints
        if self._pinhole_size is not None:
            keypoints = keypoints * (self._pinhole_size[0] / frame_shape[1])
        self.rec.log(KEYPOINTS, rr.Points2D(keypoints, colors=SOURCE_COLORS[refined.source], radii=2.0))
        if refined.map_failure is not None:
            self.rec.log(MAP_FAILURE, rr.TextLog(f"map localisation failed: {refined.map_failure}",
                                                 level=rr.TextLogLevel.WARN))

    def _segment(self, kind: str, position: np.ndarray) -> None:
        previous = self._last.get(kind)
        if previous is not None:
            self.rec.log(f"{TRAJECTORY}/{kind}", rr.LineStrips3D([[previous, position]]))
        self._last[kind] = position

    def break_trajectories(self) -> None:
        """No segment joins the next frame to the previous one (after a gap in the stream)."""
        self._last.clear()

    def log_latency(self, frame_index: int, time_s: float, latency_ms: dict[str, float],
                    map_fix_age_ms: float | None = None) -> None:
        self._set_time(frame_index, time_s)
        for stage, ms in latency_ms.items():
            self.rec.log(f"{LATENCY}/{stage}", rr.Scalars(ms))
        if map_fix_age_ms is not None:
            self.rec.log(MAP_FIX_AGE, rr.Scalars(map_fix_age_ms))

    def warn(self, message: str, frame_index: int, time_s: float) -> None:
        self._set_time(frame_index, time_s)
        self.rec.log(LOG, rr.TextLog(message, level=rr.TextLogLevel.WARN))

    def info(self, message: str) -> None:
        self.rec.log(LOG, rr.TextLog(message, level=rr.TextLogLevel.INFO))

    def check_output(self, frame_index: int) -> None:
        """Stop before the recording's disk is full (or when its folder is gone), while everything logged so
        far can still be written: the first write Rerun's file writer fails would lose its buffer."""
        if self._partial is None:
            return
        folder = self._partial.parent
        if not self._partial.exists():
            raise RecordingWriteError(f"cannot write {self.path}: {folder} was removed while recording "
                                      f"(stopped at frame {frame_index})")
        free = free_bytes(folder)
        if free is not None and free < max(MIN_FREE_BYTES, FREE_SECONDS * sum(self._recent_bytes)):
            raise RecordingWriteError(f"cannot write {self.path}: no space left on its disk ({free / 2**20:.1f} MiB "
                                      f"free; stopped at frame {frame_index})")

    def close(self) -> Path | None:
        """Flush, finalise the file (footer) and move it into place; returns its path. A file Rerun could not
        finish writing stays under its ``.partial`` name and is named in the error."""
        try:
            self.rec.flush()
            self.rec.disconnect()
        except RuntimeError as e:  # Rerun's file writer failed (e.g. the disk filled faster than checked)
            if self._partial is None:
                raise
            raise RecordingWriteError(f"cannot write {self.path}: {e}; what was written is in {self._partial}") from e
        if self._partial is not None:
            if not self._partial.exists():
                raise RecordingWriteError(f"cannot write {self.path}: {self._partial.parent} was removed while "
                                          "recording")
            self._partial.replace(self.path)
        return self.path


# ----------------------------------------------------------------------------- reloc.label's reconstruction
def record_reconstruction(rec, poses: dict[str, Pose], path: str, test_names: set[str]) -> None:
    """reloc.label's recording of a pycolmap reconstruction: sparse points (coloured), each video's path and
    one camera frustum per frame."""
    stream = rr.RecordingStream(f"{APPLICATION_ID}_label")
    stream.save(path)
    stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    points = rec.points3D.values()
    stream.log("world/points", rr.Points3D([p.xyz for p in points], colors=[p.color for p in points],
                                           radii=rr.Radius.ui_points(1.5)), static=True)
    for group in ("train", "test"):  # each video's path, in frame order
        names = sorted(n for n in poses if (n in test_names) == (group == "test"))
        if len(names) > 1:
            strip = np.array([poses[n].position for n in names])
            stream.log(f"world/trajectory/{group}", rr.LineStrips3D([strip]), static=True)
    centres = np.array([p.position for p in poses.values()])
    frustum = 0.03 * float(np.ptp(centres, axis=0).max())  # frustum size: a small fraction of the scene
    for image in rec.images.values():
        if not image.has_pose:
            continue
        pose, cam = poses[image.name], image.camera
        group = "test" if image.name in test_names else "train"
        entity = f"world/cameras/{group}/{Path(image.name).stem}"
        stream.log(entity, transform(pose), static=True)
        pinhole = rr.Pinhole(focal_length=[cam.focal_length_x, cam.focal_length_y],
                             principal_point=[cam.principal_point_x, cam.principal_point_y],
                             resolution=[cam.width, cam.height], camera_xyz=rr.ViewCoordinates.RDF,
                             image_plane_distance=frustum)
        stream.log(f"{entity}/image", pinhole, static=True)
    stream.flush()


# ----------------------------------------------------------------------------- the paper report's saliency
def record_saliency(path: str | Path, frames: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]) -> Path:
    """The saliency figure as a recording: per test frame (timeline ``frame``) the crop the network sees
    (``saliency/crop``), the gradient magnitude in [0, 1] (``saliency/gradient``, a depth-style image with
    a colour map) and the overlay (``saliency/overlay``). ``frames``: (name, crop, saliency, overlay)."""
    stream = rr.RecordingStream(f"{APPLICATION_ID}_saliency", recording_id=uuid.uuid4())
    stream.save(str(path))
    stream.send_blueprint(rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial2DView(origin="saliency/crop", name="what the network sees"),
        rrb.Spatial2DView(origin="saliency/gradient", name="|d pose / d pixel|"),
        rrb.Spatial2DView(origin="saliency/overlay", name="overlay"))))
    for i, (name, crop, saliency, mixed) in enumerate(frames):
        stream.set_time(TIMELINE_FRAME, sequence=i)
        stream.log("saliency/crop", rr.Image(crop))
        stream.log("saliency/gradient", rr.DepthImage(saliency.astype(np.float32), colormap="inferno"))
        stream.log("saliency/overlay", rr.Image(mixed))
        stream.log(LOG, rr.TextLog(f"frame {i}: {name}"))
    stream.flush()
    return Path(path)
