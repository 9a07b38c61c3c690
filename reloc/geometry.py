"""The one pose type of reloc, and every conversion to and from dataset conventions.

Convention used everywhere inside reloc:
  * ``Pose.position``: camera centre C in world coordinates (dataset units).
  * ``Pose.quaternion``: unit quaternion (w, x, y, z) of the camera-to-world rotation R_cw.
  * camera axes are OpenCV's: x right, y down, z forward.
So a point X_c in camera coordinates is X_w = R_cw @ X_c + C.

Each dataset convention is converted by one named function below; nothing else in the
package builds rotations from raw dataset numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# OpenGL / nerfstudio camera axes (x right, y up, z backward) -> OpenCV axes: flip y and z.
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])


# ----------------------------------------------------------------------------- quaternions (w, x, y, z)
def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("cannot normalise a zero quaternion")
    return q / n


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, dtype=np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = quat_normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"expected a 3x3 rotation, got shape {R.shape}")
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = quat_normalize(np.array(q))
    return q if q[0] >= 0 else -q


# Largest |R^T R - I| accepted as "a rotation with rounding noise": 7-Scenes pose files reach 1.5e-4, nerfstudio
# exports ~1e-15; 1e-2 still rejects any matrix that is not meant as a rotation (zeros, scales, shears).
ROTATION_TOLERANCE = 1e-2


def rotation_problem(R: np.ndarray) -> str | None:
    """Why ``R`` is not a proper rotation (within ROTATION_TOLERANCE), or None if it is one."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        return f"not a 3x3 matrix (shape {R.shape})"
    if not np.all(np.isfinite(R)):
        return "not finite (NaN or infinity)"
    defect = float(np.abs(R.T @ R - np.eye(3)).max())
    if defect > ROTATION_TOLERANCE:
        return f"not orthonormal (max |R^T R - I| = {defect:.3g} > {ROTATION_TOLERANCE:g})"
    if np.linalg.det(R) < 0:
        return "a reflection (determinant -1), not a rotation"
    return None


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation to a slightly non-orthogonal matrix (dataset files carry ~1e-7 noise). Anything
    further from a rotation than ROTATION_TOLERANCE (NaN, all zeros, a reflection) raises ValueError
    instead of being silently mapped to some rotation."""
    problem = rotation_problem(R)
    if problem:
        raise ValueError(f"rotation matrix is {problem}")
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    return U @ Vt


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v)
    if angle < 1e-12:
        return quat_normalize(np.array([1.0, *(0.5 * v)]))
    axis = v / angle
    return np.array([np.cos(angle / 2), *(np.sin(angle / 2) * axis)])


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    q = quat_normalize(q)
    if q[0] < 0:  # shortest rotation
        q = -q
    s = np.linalg.norm(q[1:])
    if s < 1e-12:
        return 2.0 * q[1:]
    return 2.0 * np.arctan2(s, q[0]) * q[1:] / s


def average_quaternions(qs: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Sign-invariant mean rotation (Markley et al. 2007): top eigenvector of sum w q q^T."""
    qs = quat_normalize(np.asarray(qs, dtype=np.float64).reshape(-1, 4))
    w = np.ones(len(qs)) if weights is None else np.asarray(weights, dtype=np.float64)
    M = (qs * w[:, None]).T @ qs
    _, vecs = np.linalg.eigh(M)
    q = vecs[:, -1]
    return q if q[0] >= 0 else -q


# ----------------------------------------------------------------------------- the pose type
@dataclass(frozen=True)
class Pose:
    """Camera centre + unit quaternion (w, x, y, z) of the camera-to-world rotation, OpenCV axes."""

    position: np.ndarray
    quaternion: np.ndarray

    def __post_init__(self):
        p = np.asarray(self.position, dtype=np.float64).reshape(3)
        q = quat_normalize(np.asarray(self.quaternion, dtype=np.float64).reshape(4))
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "quaternion", q)

    @property
    def rotation(self) -> np.ndarray:
        """Camera-to-world rotation matrix R_cw."""
        return quat_to_rotmat(self.quaternion)

    def camera_to_world(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.position
        return T

    def world_to_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """(R_wc, t) with X_c = R_wc @ X_w + t, i.e. t = -R_wc @ C."""
        R_wc = self.rotation.T
        return R_wc, -R_wc @ self.position

    @classmethod
    def from_camera_to_world(cls, T: np.ndarray) -> Pose:
        T = np.asarray(T, dtype=np.float64)
        if T.shape not in ((4, 4), (3, 4)):
            raise ValueError(f"expected a 4x4 or 3x4 matrix, got shape {T.shape}")
        return cls(T[:3, 3], rotmat_to_quat(orthonormalize(T[:3, :3])))

    def __repr__(self) -> str:
        p = np.array2string(self.position, precision=3)
        q = np.array2string(self.quaternion, precision=4)
        return f"Pose(position={p}, quaternion_wxyz={q})"


# ----------------------------------------------------------------------------- dataset conventions
def pose_from_sevenscenes(T_cw: np.ndarray) -> Pose:
    """7-Scenes ``frame-XXXXXX.pose.txt``: camera-to-world 4x4, OpenCV (Kinect) camera axes, metres."""
    return Pose.from_camera_to_world(T_cw)


def pose_from_nerfstudio(transform_matrix: np.ndarray) -> Pose:
    """nerfstudio ``transform_matrix``: camera-to-world with OpenGL camera axes (y up, z backward)."""
    T = np.array(transform_matrix, dtype=np.float64)  # a copy
    T[:3, :3] = T[:3, :3] @ _GL_TO_CV
    return Pose.from_camera_to_world(T)


def pose_to_nerfstudio(pose: Pose) -> np.ndarray:
    T = pose.camera_to_world()
    T[:3, :3] = T[:3, :3] @ _GL_TO_CV
    return T


def pose_from_world_to_camera(R_wc: np.ndarray, t: np.ndarray) -> Pose:
    """A world-to-camera transform X_c = R_wc @ X_w + t (OpenCV axes), as pycolmap's cam_from_world."""
    R_wc = orthonormalize(R_wc)
    return Pose(-R_wc.T @ np.asarray(t, dtype=np.float64), rotmat_to_quat(R_wc.T))


def pose_to_colmap(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP ``images.txt``: (qvec_wxyz, tvec) of the world-to-camera transform."""
    R_wc, t = pose.world_to_camera()
    return rotmat_to_quat(R_wc), t


def pose_from_cambridge(centre_xyz: np.ndarray, q_wpqr: np.ndarray) -> Pose:
    """Cambridge Landmarks ``dataset_*.txt``: camera centre and the world-to-camera quaternion
    (W, P, Q, R), as VisualSFM writes them (so t = -R_wc @ C)."""
    return Pose(centre_xyz, quat_conjugate(quat_normalize(q_wpqr)))


def pose_to_cambridge(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    q = quat_conjugate(pose.quaternion)
    return pose.position.copy(), (q if q[0] >= 0 else -q)


def pose_to_tum(pose: Pose) -> np.ndarray:
    """TUM trajectory row without timestamp: tx ty tz qx qy qz qw (camera-to-world)."""
    w, x, y, z = pose.quaternion
    return np.array([*pose.position, x, y, z, w])


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Rerun and TUM order quaternions x, y, z, w."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


# ----------------------------------------------------------------------------- errors and alignment
def position_error(a: Pose, b: Pose) -> float:
    """Distance between camera centres (dataset units)."""
    return float(np.linalg.norm(a.position - b.position))


def rotation_error_deg(a: Pose, b: Pose) -> float:
    """Angle of the relative rotation, degrees; q and -q are the same rotation."""
    d = abs(float(np.dot(a.quaternion, b.quaternion)))
    return float(np.degrees(2.0 * np.arccos(min(1.0, d))))


def pose_errors(predicted: list[Pose], truth: list[Pose]) -> tuple[np.ndarray, np.ndarray]:
    pos = np.array([position_error(p, t) for p, t in zip(predicted, truth, strict=True)])
    rot = np.array([rotation_error_deg(p, t) for p, t in zip(predicted, truth, strict=True)])
    return pos, rot


@dataclass(frozen=True)
class Sim3:
    """x -> scale * R @ x + t."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply_points(self, x: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(x) @ self.rotation.T + self.translation

    def apply_pose(self, pose: Pose) -> Pose:
        q = rotmat_to_quat(self.rotation)
        return Pose(self.apply_points(pose.position[None])[0], quat_multiply(q, pose.quaternion))


def umeyama_sim3(source: np.ndarray, target: np.ndarray) -> Sim3:
    """Least-squares similarity taking ``source`` points (N,3) onto ``target`` (Umeyama 1991)."""
    src, dst = np.asarray(source, float), np.asarray(target, float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError("umeyama_sim3 needs two (N, 3) arrays with N >= 3")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = U @ S @ Vt
    var_s = (xs**2).sum() / len(src)
    scale = float(np.trace(np.diag(D) @ S) / var_s)
    return Sim3(scale, R, mu_d - scale * R @ mu_s)


def pose_from_tum(row: np.ndarray) -> Pose:
    """TUM trajectory row without timestamp (tx ty tz qx qy qz qw, camera-to-world): inverse of pose_to_tum."""
    tx, ty, tz, qx, qy, qz, qw = np.asarray(row, dtype=np.float64).reshape(7)
    return Pose([tx, ty, tz], [qw, qx, qy, qz])


def random_view_rotation(max_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Quaternion (w, x, y, z) of a random turn of a handheld camera: R_orig_virtual, so that R_cw(turned) =
    R_cw(orig) @ R_orig_virtual. Yaw (about the camera's y axis) up to ``max_deg``, pitch (x) up to a third
    of it (frames are wider than tall), roll (z) up to a sixth."""
    yaw, pitch, roll = np.radians(max_deg) * rng.uniform(-1, 1, 3) * np.array([1.0, 1 / 3, 1 / 6])
    return rotvec_to_quat(np.array([pitch, yaw, roll]))


def rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b`` (Rodrigues)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-9:  # opposite: turn half way around any axis perpendicular to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    K = skew(v)
    return np.eye(3) + K + K @ K / (1 + c)


def skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
