"""Synthetic training views from other positions, rendered from sparse depth (LENS-style augmentation).

A pose regressor only sees the places its training frames were taken from; test frames a few metres
away look like nothing it knows, so it snaps to some training place. This module gives it views from
between and beside the training cameras:

1. ``sparse_depths``: SIFT matches between each training frame and its nearest training cameras
   (similar viewing direction), triangulated with the known poses -> pixels with depth.
2. ``render_view``: inverse depth interpolated over the image (Delaunay, nearest outside the hull),
   every pixel moved to the virtual camera, nearer pixels drawn over farther ones; cracks inpainted,
   what the original frame never saw left mid grey (zero after normalisation).
3. ``NovelViews.render``: a few such views per training frame, with their exact poses as labels.

The geometry is exact; the images are approximate where the interpolated depth is wrong (occlusion
edges), which is why the translation is kept to a fraction of the scene depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import Delaunay, cKDTree
from tqdm import tqdm

from reloc.datasets import Intrinsics
from reloc.geometry import Pose, quat_multiply, quat_to_rotmat, rotmat_to_quat

FILL = 127  # mid grey: zero after normalisation


@dataclass(frozen=True)
class NovelViewConfig:
    views_per_frame: int = 4
    partners: int = 3  # triangulate each frame against its nearest training cameras ...
    max_partner_angle_deg: float = 30.0  # ... that look in a similar direction
    shift_fraction: float = 0.25  # translation up to this fraction of the frame's near depth ...
    near_percentile: float = 20.0  # ... this percentile of its triangulated depths (near things move most)
    max_shift_spacings: float = 5.0  # and at most this many times the median spacing of the training cameras
    max_reprojection_px: float = 2.0
    min_points: int = 30  # fewer triangulated points: no synthetic views of that frame


@dataclass
class SparseDepth:
    uv: np.ndarray  # (N, 2) pixels of the original-size image
    depth: np.ndarray  # (N,) along the camera's z axis, scene units


# ----------------------------------------------------------------------------- triangulation
def projection_matrix(K: np.ndarray, pose: Pose) -> np.ndarray:
    R_wc = quat_to_rotmat(pose.quaternion)
    return K @ np.hstack([R_wc.T, (-R_wc.T @ pose.position)[:, None]])


def intrinsics_matrix(k: Intrinsics) -> np.ndarray:
    return np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])


def partner_indices(poses: list[Pose], i: int, cfg: NovelViewConfig) -> list[int]:
    """The nearest other training cameras that look within ``max_partner_angle_deg`` of camera i."""
    centres = np.stack([p.position for p in poses])
    axis = quat_to_rotmat(poses[i].quaternion)[:, 2]
    axes = np.stack([quat_to_rotmat(p.quaternion)[:, 2] for p in poses])
    similar = axes @ axis > np.cos(np.radians(cfg.max_partner_angle_deg))
    dist = np.linalg.norm(centres - centres[i], axis=1)
    candidates = [j for j in np.argsort(dist) if j != i and similar[j] and dist[j] > 1e-9]
    return candidates[:cfg.partners]


def triangulate_pair(kp_a, des_a, kp_b, des_b, P_a, P_b, cfg: NovelViewConfig) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-test matches triangulated with the known projections; returns (uv in a, depth in a)."""
    if des_a is None or des_b is None or len(des_a) < 2 or len(des_b) < 2:
        return np.empty((0, 2)), np.empty(0)
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(des_a, des_b, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < 0.75 * m[1].distance]
    if not good:
        return np.empty((0, 2)), np.empty(0)
    ua = np.float64([kp_a[m.queryIdx].pt for m in good])
    ub = np.float64([kp_b[m.trainIdx].pt for m in good])
    X = cv2.triangulatePoints(P_a, P_b, ua.T, ub.T)
    X = (X[:3] / X[3]).T
    keep = np.ones(len(X), bool)
    depths = []
    for P, u in ((P_a, ua), (P_b, ub)):
        x = (P @ np.hstack([X, np.ones((len(X), 1))]).T).T
        z = x[:, 2]
        err = np.linalg.norm(x[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None] - u, axis=1)
        keep &= (z > 0) & (err < cfg.max_reprojection_px)
        depths.append(z)
    return ua[keep], depths[0][keep]  # K's last row is (0, 0, 1), so z is the depth in camera a


def sparse_depths(gray_images: list[np.ndarray], poses: list[Pose], k: Intrinsics,
                  cfg: NovelViewConfig = NovelViewConfig(), quiet: bool = False) -> list[SparseDepth]:
    """Triangulated pixels with depth for every frame (original image size, intrinsics ``k``)."""
    sift = cv2.SIFT_create(nfeatures=2000)
    feats = [sift.detectAndCompute(g, None) for g in tqdm(gray_images, desc="SIFT", leave=False, disable=quiet)]
    K = intrinsics_matrix(k)
    P = [projection_matrix(K, p) for p in poses]
    out = []
    for i in tqdm(range(len(poses)), desc="triangulating", leave=False, disable=quiet):
        uv, depth = [np.empty((0, 2))], [np.empty(0)]
        for j in partner_indices(poses, i, cfg):
            a, b = triangulate_pair(*feats[i], *feats[j], P[i], P[j], cfg)
            uv.append(a)
            depth.append(b)
        uv, depth = drop_depth_outliers(np.concatenate(uv), np.concatenate(depth))
        # one depth per pixel position (a keypoint matched to several partners): keep the median
        keys, inverse = np.unique(np.round(uv).astype(int), axis=0, return_inverse=True)
        med = np.array([np.median(depth[inverse.ravel() == n]) for n in range(len(keys))]) if len(keys) else depth
        out.append(SparseDepth(keys.astype(np.float64), med))
    return out


def drop_depth_outliers(uv: np.ndarray, depth: np.ndarray, neighbours: int = 8, max_ratio: float = 2.0):
    """Drop points whose depth is off by more than ``max_ratio`` from the median of their image
    neighbours (wrong matches that passed the reprojection test, mostly along epipolar lines)."""
    if len(depth) <= neighbours:
        return uv, depth
    _, nn = cKDTree(uv).query(uv, neighbours + 1)
    ratio = depth / np.median(depth[nn[:, 1:]], axis=1)
    keep = (ratio < max_ratio) & (ratio > 1 / max_ratio)
    return uv[keep], depth[keep]


# ----------------------------------------------------------------------------- rendering
def dense_inverse_depth(uv: np.ndarray, depth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Inverse depth at every pixel: linear over the Delaunay triangles of ``uv``, nearest outside."""
    h, w = shape
    grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 2).astype(np.float64)
    inv = 1.0 / depth
    tri = Delaunay(uv)
    simplex = tri.find_simplex(grid)
    inside = simplex >= 0
    # barycentric weights by hand: scipy's LinearNDInterpolator is ~20x slower here when other
    # processes load the CPU (its evaluation spins threads)
    T = tri.transform[simplex[inside]]
    b = np.einsum("nij,nj->ni", T[:, :2], grid[inside] - T[:, 2])
    weights = np.hstack([b, 1.0 - b.sum(1, keepdims=True)])
    dense = np.empty(len(grid))
    dense[inside] = (weights * inv[tri.simplices[simplex[inside]]]).sum(1)
    if (~inside).any():
        dense[~inside] = inv[cKDTree(uv).query(grid[~inside])[1]]
    return dense.reshape(h, w)


def render_view(rgb: np.ndarray, K: np.ndarray, inverse_depth: np.ndarray, R_orig_virtual: np.ndarray,
                shift_in_orig: np.ndarray) -> np.ndarray:
    """The image of a virtual camera at ``shift_in_orig`` (original camera frame) turned by
    ``R_orig_virtual``, made by moving every pixel of ``rgb`` with its depth (z-buffered splatting)."""
    h, w = rgb.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u.ravel(), v.ravel(), np.ones(u.size)]) * (1.0 / inverse_depth.ravel())
    X = np.linalg.inv(K) @ rays  # 3 x HW points in the original camera frame
    Xv = R_orig_virtual.T @ (X - np.asarray(shift_in_orig, dtype=np.float64)[:, None])
    z = Xv[2]
    x = K @ Xv
    with np.errstate(divide="ignore", invalid="ignore"):
        tu, tv = np.round(x[0] / z).astype(np.int64, copy=False), np.round(x[1] / z).astype(np.int64, copy=False)
    ok = (z > 1e-6) & (tu >= 0) & (tu < w) & (tv >= 0) & (tv < h)
    src = np.flatnonzero(ok)
    src = src[np.argsort(-z[src], kind="stable")]  # far first, so nearer pixels are written last
    out = np.full_like(rgb, FILL)
    seen = np.zeros((h, w), np.uint8)
    out[tv[src], tu[src]] = rgb.reshape(-1, rgb.shape[2])[src]
    seen[tv[src], tu[src]] = 1
    # cracks (unseen pixels surrounded by seen ones) come from magnification: inpaint them; larger
    # unseen areas are content the original frame never saw: leave them grey
    closed = cv2.morphologyEx(seen, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    cracks = ((closed > 0) & (seen == 0)).astype(np.uint8)
    if cracks.any():
        out = cv2.inpaint(out, cracks, 2, cv2.INPAINT_TELEA)
    return out


# ----------------------------------------------------------------------------- the training views
@dataclass
class NovelViews:
    """Rendered views of the training frames: ``images[i]`` lists frame i's views and ``poses[i]``
    their poses (empty for a frame without enough triangulated points)."""

    images: list[list[np.ndarray]]
    poses: list[list[Pose]]

    @property
    def count(self) -> int:
        return sum(len(v) for v in self.images)

    @classmethod
    def render(cls, resized: list[np.ndarray], gray_originals: list[np.ndarray], poses: list[Pose],
               k: Intrinsics, rng: np.random.Generator, cfg: NovelViewConfig = NovelViewConfig(),
               quiet: bool = False) -> NovelViews:
        depths = sparse_depths(gray_originals, poses, k, cfg, quiet)
        max_radius = cfg.max_shift_spacings * camera_spacing(poses)
        images, out_poses = [], []
        for img, sd, pose in tqdm(list(zip(resized, depths, poses)), desc="rendering views", leave=False,
                                  disable=quiet):
            if len(sd.depth) < cfg.min_points:
                images.append([])
                out_poses.append([])
                continue
            h, w = img.shape[:2]
            kr = k.scaled_to(w, h)
            K = intrinsics_matrix(kr)
            uv = sd.uv * [w / k.width, h / k.height]
            inv = dense_inverse_depth(uv, sd.depth, (h, w))
            radius = min(max_radius, cfg.shift_fraction * float(np.percentile(sd.depth, cfg.near_percentile)))
            views, vposes = [], []
            for _ in range(cfg.views_per_frame):
                shift = radius * rng.uniform(-1, 1, 3) * [1.0, 0.25, 1.0]  # handheld: little vertical motion
                views.append(render_view(img, K, inv, np.eye(3), shift))
                vposes.append(shifted_pose(pose, shift))
            images.append(views)
            out_poses.append(vposes)
        return cls(images, out_poses)


def camera_spacing(poses: list[Pose]) -> float:
    """Median distance from each training camera to its nearest neighbour."""
    centres = np.stack([p.position for p in poses])
    return float(np.median(cKDTree(centres).query(centres, 2)[0][:, 1]))


def shifted_pose(pose: Pose, shift_in_camera: np.ndarray, R_orig_virtual: np.ndarray | None = None) -> Pose:
    """The pose of a camera moved by ``shift_in_camera`` (camera axes) and turned by ``R_orig_virtual``."""
    R_wc = quat_to_rotmat(pose.quaternion)
    q = pose.quaternion if R_orig_virtual is None else quat_multiply(pose.quaternion, rotmat_to_quat(R_orig_virtual))
    return Pose(pose.position + R_wc @ np.asarray(shift_in_camera, dtype=np.float64), q)
