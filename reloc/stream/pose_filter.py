"""Kalman filter for a stream of camera poses (filterpy).

Two independent linear filters, each with the state [value (3), rate (3)] and a constant-velocity model:
  * position: camera centre p and velocity v, in world units; measured directly.
  * orientation: an error state around a nominal quaternion q̂ (never the raw quaternion components):
    δθ, the rotation vector of q̂⁻¹ ⊗ q in the camera frame, and ω, the angular velocity. A measurement
    q_meas enters as δθ_meas = log(q̂⁻¹ ⊗ q_meas); after every step δθ is folded into q̂ (q̂ ← q̂ ⊗ exp(δθ),
    renormalised) and zeroed, so δθ stays small and q ≡ -q never matters.

Noise levels follow the scene's size, the frame rate and the way the training camera moved
(:meth:`FilterConfig.for_scene`, :func:`typical_motion`), so the same defaults fit a 3 m room at 30 fps and
a 100 m street at 10 fps; every level can be overridden.
A measurement whose innovation is improbable (squared Mahalanobis distance d² above a chi-square gate) is
damped rather than followed: its noise is inflated by d²/gate, so one wild prediction barely moves the
estimate. After ``max_rejections`` damped measurements in a row (the track is lost, not the measurement
wrong), or after a gap in the frames, that filter restarts from the measurement.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from reloc.errors import ConfigError
from reloc.geometry import Pose, quat_conjugate, quat_multiply, quat_normalize, quat_to_rotvec, rotvec_to_quat

CHI2_3DOF_999 = 16.27  # 99.9 % quantile of chi-square with 3 degrees of freedom


@dataclass(frozen=True)
class FilterConfig:
    """Noise levels (standard deviations) and the rules for gating and resets."""

    position_measurement_std: float = 0.5  # scene units: PoseNet's typical position error
    position_acceleration_std: float = 1.0  # scene units / s², white-noise acceleration
    initial_speed_std: float = 1.0  # scene units / s, velocity uncertainty at a (re)start
    rotation_measurement_std_deg: float = 8.0  # PoseNet: 3-10° (paper)
    angular_acceleration_std_deg: float = 60.0  # ° / s²
    initial_angular_speed_std_deg: float = 30.0  # ° / s
    gate: float = CHI2_3DOF_999  # squared Mahalanobis distance above which a measurement is damped
    max_rejections: int = 5  # after this many damped measurements in a row: restart from the next one
    frame_interval_s: float = 1 / 30  # expected time between frames
    max_gap_frames: float = 3.0  # a step longer than this many frame intervals is a gap: restart

    # Fractions of the scene extent (diagonal of the training cameras' bounding box) used by for_scene.
    MEASUREMENT_PER_EXTENT = 0.05  # PoseNet's errors are a few % of the scene (paper: 1-10 %)
    SPEED_PER_EXTENT = 0.2  # without a training walk: a fifth of the scene per second ...
    ANGULAR_SPEED_DEG = 30.0  # ... turning 30° per second

    @classmethod
    def for_scene(cls, extent: float, fps: float, motion: Motion | None = None, **overrides) -> FilterConfig:
        """Defaults for a scene of ``extent`` units filmed at ``fps`` frames per second by a camera moving
        like ``motion`` (see :func:`typical_motion`; default: :meth:`Motion.default`)."""
        if not (extent > 0 and np.isfinite(extent)):
            raise ConfigError(f"scene extent must be a positive number, got {extent}")
        if not (fps > 0 and np.isfinite(fps)):
            raise ConfigError(f"frame rate must be a positive number, got {fps}")
        motion = motion or Motion.default(extent)
        cfg = cls(
            position_measurement_std=cls.MEASUREMENT_PER_EXTENT * extent,
            position_acceleration_std=motion.acceleration,
            initial_speed_std=motion.speed,
            angular_acceleration_std_deg=motion.angular_acceleration_deg,
            initial_angular_speed_std_deg=motion.angular_speed_deg,
            frame_interval_s=1.0 / fps,
        )
        return replace(cfg, **overrides)


@dataclass(frozen=True)
class Motion:
    """How the camera moves: typical speeds, and the standard deviation of its accelerations (per axis)."""

    speed: float  # scene units / s
    acceleration: float  # scene units / s²
    angular_speed_deg: float  # ° / s
    angular_acceleration_deg: float  # ° / s²

    @classmethod
    def default(cls, extent: float) -> Motion:
        """Without a training walk to learn from: a fifth of the scene and 30° a second, each of which may
        change by its own size within a second."""
        speed = FilterConfig.SPEED_PER_EXTENT * extent
        return cls(speed, speed, FilterConfig.ANGULAR_SPEED_DEG, FilterConfig.ANGULAR_SPEED_DEG)


# Median of the norm of a 3-d standard normal vector: turns a median step length into a per-axis std.
_MEDIAN_NORM_3D = 1.538


def typical_motion(train_positions: np.ndarray | None, train_quaternions: np.ndarray | None, extent: float,
                   fps: float) -> Motion:
    """The training walk's own motion statistics, per frame, taken at ``fps`` (i.e. assuming the query is
    filmed like the training walk): median step (speed), median second difference (acceleration), and the
    same for the rotation. Medians, so gaps in the training sequence barely matter; bounded so a training
    set in random order (huge steps) can only make the filter follow its measurements more closely."""
    if train_positions is None or train_quaternions is None or len(train_positions) < 4:
        return Motion.default(extent)
    p = np.asarray(train_positions, dtype=np.float64)
    q = np.asarray(train_quaternions, dtype=np.float64)
    step = np.median(np.linalg.norm(np.diff(p, axis=0), axis=1))
    accel = np.median(np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=1)) / _MEDIAN_NORM_3D
    turns = np.array([quat_to_rotvec(quat_multiply(quat_conjugate(a), b)) for a, b in itertools.pairwise(q)])
    turn = np.degrees(np.median(np.linalg.norm(turns, axis=1)))
    turn_accel = np.degrees(np.median(np.linalg.norm(np.diff(turns, axis=0), axis=1))) / _MEDIAN_NORM_3D
    return Motion(
        speed=float(np.clip(step * fps, 0.01 * extent, 10.0 * extent)),
        acceleration=float(np.clip(accel * fps**2, 0.01 * extent, 100.0 * extent)),
        angular_speed_deg=float(np.clip(turn * fps, 1.0, 3600.0)),
        angular_acceleration_deg=float(np.clip(turn_accel * fps**2, 1.0, 36000.0)),
    )


def _constant_velocity_filter(dt: float, acceleration_std: float) -> KalmanFilter:
    """State [x (3), dx/dt (3)]; the first three are measured (each update brings its own covariance)."""
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    _set_step(kf, dt, acceleration_std)
    return kf


def _set_step(kf: KalmanFilter, dt: float, acceleration_std: float) -> None:
    kf.F = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
    kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=acceleration_std**2, block_size=3, order_by_dim=False)


def _restart(kf: KalmanFilter, value: np.ndarray, value_cov: np.ndarray, rate_std: float) -> None:
    kf.x = np.concatenate([value, np.zeros(3)])[:, None]
    kf.P = np.block([[value_cov, np.zeros((3, 3))], [np.zeros((3, 3)), np.eye(3) * rate_std**2]])


def _gated_update(kf: KalmanFilter, z: np.ndarray, gate: float, R: np.ndarray) -> bool:
    """Kalman update with measurement covariance ``R``; beyond the gate (squared Mahalanobis distance d² of
    the innovation) the noise is further inflated by d²/gate for this update only (a Huber-like robust
    update). Returns whether it passed the gate."""
    y = z - (kf.H @ kf.x).ravel()
    d2 = float(y @ np.linalg.solve(kf.H @ kf.P @ kf.H.T + R, y))
    ok = d2 <= gate
    kf.update(z, R=R if ok else R * (d2 / gate))
    return ok


@dataclass(frozen=True)
class MeasurementNoise:
    """The uncertainty of one measured pose: its position covariance (3x3, scene units²) and the std of its
    orientation (degrees, isotropic). ``trusted``: a geometric pose (map localisation) that restarts the
    filter instead of being damped when the filter's own state disagrees with it."""

    position_cov: np.ndarray
    rotation_std_deg: float
    trusted: bool = False


@dataclass
class FilterStep:
    pose: Pose
    status: str  # "start", "update", "damped" (both parts beyond the gate), "partial" (one part damped)


class PoseFilter:
    """Feed it one measured pose per frame with the frame's time; it returns the filtered pose."""

    def __init__(self, config: FilterConfig = FilterConfig()):
        self.config = config
        c = config
        dt = c.frame_interval_s
        self._pos = _constant_velocity_filter(dt, c.position_acceleration_std)
        self._rot = _constant_velocity_filter(dt, np.radians(c.angular_acceleration_std_deg))
        self._q_nominal: np.ndarray | None = None
        self._last_time: float | None = None
        self._pos_rejections = 0
        self._rot_rejections = 0

    def step(self, measured: Pose, time_s: float, noise: MeasurementNoise | None = None) -> FilterStep:
        """The measurement's uncertainty is ``noise`` (a PnP solution's covariance, PoseNet's confidence:
        see :func:`posenet_noise`), or the configured levels."""
        noise = noise or self.default_noise()
        if self._needs_restart(time_s):
            return self._start(measured, time_s, noise)
        self._predict(time_s - self._last_time)
        self._last_time = time_s
        pos_ok = self._update_position(measured.position, noise.position_cov)
        rot_ok = self._update_rotation(measured.quaternion, np.radians(noise.rotation_std_deg))
        lost = self._pos_rejections > self.config.max_rejections or self._rot_rejections > self.config.max_rejections
        if lost or (noise.trusted and not (pos_ok and rot_ok)):
            return self._start(measured, time_s, noise)
        status = "update" if pos_ok and rot_ok else "damped" if not (pos_ok or rot_ok) else "partial"
        return FilterStep(self.pose(), status)

    def pose(self) -> Pose:
        return Pose(self._pos.x[:3, 0], self._q_nominal)

    def default_noise(self, scale: float = 1.0) -> MeasurementNoise:
        c = self.config
        return MeasurementNoise(np.eye(3) * (scale * c.position_measurement_std) ** 2,
                                scale * c.rotation_measurement_std_deg)

    def snapshot(self) -> tuple:
        """Everything the next ``step`` depends on, to go back to (``restore``): the two filters' means and
        covariances (their transition and noise matrices are rebuilt from dt at every step)."""
        return (self._pos.x.copy(), self._pos.P.copy(), self._rot.x.copy(), self._rot.P.copy(),
                None if self._q_nominal is None else self._q_nominal.copy(), self._last_time,
                self._pos_rejections, self._rot_rejections)

    def restore(self, state: tuple) -> None:
        pos_x, pos_P, rot_x, rot_P, q, self._last_time, self._pos_rejections, self._rot_rejections = state
        self._pos.x, self._pos.P, self._rot.x, self._rot.P = pos_x.copy(), pos_P.copy(), rot_x.copy(), rot_P.copy()
        self._q_nominal = None if q is None else q.copy()

    # ------------------------------------------------------------------ internals
    def _needs_restart(self, time_s: float) -> bool:
        if self._q_nominal is None:  # not started
            return True
        dt = time_s - self._last_time
        return not (0 < dt <= self.config.max_gap_frames * self.config.frame_interval_s)

    def _start(self, measured: Pose, time_s: float, noise: MeasurementNoise) -> FilterStep:
        c = self.config
        _restart(self._pos, measured.position, noise.position_cov, c.initial_speed_std)
        _restart(self._rot, np.zeros(3), np.eye(3) * np.radians(noise.rotation_std_deg) ** 2,
                 np.radians(c.initial_angular_speed_std_deg))
        self._q_nominal = measured.quaternion.copy()
        self._last_time = time_s
        self._pos_rejections = self._rot_rejections = 0
        return FilterStep(self.pose(), "start")

    def _predict(self, dt: float) -> None:
        c = self.config
        _set_step(self._pos, dt, c.position_acceleration_std)
        _set_step(self._rot, dt, np.radians(c.angular_acceleration_std_deg))
        self._pos.predict()
        self._rot.predict()
        self._fold_rotation_error()

    def _update_position(self, z: np.ndarray, cov: np.ndarray) -> bool:
        ok = _gated_update(self._pos, z, self.config.gate, cov)
        self._pos_rejections = 0 if ok else self._pos_rejections + 1
        return ok

    def _update_rotation(self, q_measured: np.ndarray, std_rad: float) -> bool:
        # The measurement in the error state: rotation from the nominal orientation to the measured one.
        z = quat_to_rotvec(quat_multiply(quat_conjugate(self._q_nominal), q_measured))
        ok = _gated_update(self._rot, z, self.config.gate, np.eye(3) * std_rad**2)
        self._fold_rotation_error()
        self._rot_rejections = 0 if ok else self._rot_rejections + 1
        return ok

    def _fold_rotation_error(self) -> None:
        """q̂ ← q̂ ⊗ exp(δθ), δθ ← 0 (its covariance is kept: the reset Jacobian is ~identity for small δθ)."""
        delta = self._rot.x[:3, 0]
        self._q_nominal = quat_normalize(quat_multiply(self._q_nominal, rotvec_to_quat(delta)))
        self._rot.x[:3, 0] = 0.0


@dataclass
class _Measured:
    time_s: float
    before: tuple  # the filter's state before this measurement
    pose: Pose
    noise: MeasurementNoise | None


class ReplayingFilter:
    """A PoseFilter that also takes a measurement late, at its own time: it keeps the last ``horizon``
    measurements with the filter's state before each; a late one replaces the measurement of its frame
    and the ones after it are replayed (as ROS robot_localization does). The result is the pose the filter
    would have given had the late measurement come in time."""

    def __init__(self, pose_filter: PoseFilter, horizon: int = 60):
        self.filter = pose_filter
        self.config = pose_filter.config
        self.history: deque[_Measured] = deque(maxlen=horizon)

    def step(self, measured: Pose, time_s: float, noise: MeasurementNoise | None = None) -> FilterStep:
        self.history.append(_Measured(time_s, self.filter.snapshot(), measured, noise))
        return self.filter.step(measured, time_s, noise)

    def late(self, measured: Pose, time_s: float, noise: MeasurementNoise | None = None) -> FilterStep | None:
        """Fuse ``measured`` at ``time_s`` (a frame already stepped); None when that frame is no longer
        kept (older than the horizon): the measurement is then dropped."""
        entries = list(self.history)
        first = next((k for k, e in enumerate(entries) if e.time_s == time_s), None)
        if first is None:
            return None
        self.filter.restore(entries[first].before)
        entries[first] = _Measured(time_s, entries[first].before, measured, noise)
        self.history = deque(entries[:first], maxlen=self.history.maxlen)
        out = None
        for e in entries[first:]:
            out = self.step(e.pose, e.time_s, e.noise)
        return out

    def pose(self) -> Pose:
        return self.filter.pose()

    def default_noise(self, scale: float = 1.0) -> MeasurementNoise:
        return self.filter.default_noise(scale)


class FeatureConfidence:
    """How much to trust one prediction: PoseNet is accurate on images like its training images and
    unreliable on others (cf. Bayesian PoseNet's uncertainty). The measurement noise std is scaled by the
    cosine distance from the frame's 2048-d feature to its nearest training feature, relative to the
    median nearest-neighbour distance among the training features themselves: a frame as close to the
    map as training frames are to each other gets the nominal noise, one ten times farther ten times more."""

    def __init__(self, train_features: np.ndarray, bounds: tuple[float, float] = (0.1, 20.0)):
        f = np.asarray(train_features, dtype=np.float32)
        if len(f) < 2:  # one feature has no nearest neighbour: the reference would be NaN
            raise ValueError("FeatureConfidence needs at least two training features")
        self.train = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
        nearest = []
        for start in range(0, len(f), 1024):  # in blocks: N x N similarities of a big map would not fit
            block = self.train[start:start + 1024] @ self.train.T
            block[np.arange(len(block)), np.arange(start, start + len(block))] = -np.inf  # not itself
            nearest.append(1.0 - block.max(axis=1))
        self.reference = max(float(np.median(np.concatenate(nearest))), 1e-6)
        self.bounds = bounds

    def noise_scale(self, feature: np.ndarray) -> float:
        f = np.asarray(feature, dtype=np.float32)
        distance = float(1.0 - np.max(self.train @ (f / max(float(np.linalg.norm(f)), 1e-12))))
        return float(np.clip(distance / self.reference, *self.bounds))


def anchor_noise_scale(top_probability: float, reference: float = 0.5,
                       bounds: tuple[float, float] = (0.1, 20.0)) -> float:
    """How much to trust a prediction of the anchor head: the measurement noise std is scaled by
    (reference / p)², p the probability of the chosen anchor, so a head torn between two places
    (p = 0.5) gets the nominal noise and one spread over many places far more. It predicts the head's
    own error better than the feature distance (docs/experiments.md)."""
    return float(np.clip((reference / max(float(top_probability), 1e-6)) ** 2, *bounds))


def posenet_noise(pose_filter: PoseFilter, anchor_probability: float | None, feature: np.ndarray,
                  feature_confidence: FeatureConfidence | None) -> MeasurementNoise:
    """PoseNet's uncertainty for one frame: the filter's nominal level scaled by the anchor head's confidence
    (its top probability), or without an anchor head by the feature distance to the training images."""
    if anchor_probability is not None:
        return pose_filter.default_noise(anchor_noise_scale(anchor_probability))
    scale = 1.0 if feature_confidence is None else feature_confidence.noise_scale(feature)
    return pose_filter.default_noise(scale)
