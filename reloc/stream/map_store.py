"""The map beside a model: local features of the training images and the 3D points they observe,
triangulated at the KNOWN training poses (the map lives in the dataset's frame and units), plus the
model's 2048-d feature per image for retrieval. Built by
``python -m reloc.map`` and by ``reloc.train``.

Build: features of every training image -> image pairs (neighbours in time and by retrieval feature) ->
mutual-nearest matches -> epipolar check against the known relative pose -> tracks (connected matches)
-> multi-view DLT triangulation -> points kept where every kept observation reprojects within a few
pixels, in front of its camera, with enough parallax. Only observations with a 3D point are stored, each
with its pixel in its image; the images themselves are kept too (grey, at the working size, as JPEG), for
tracking against the map by projection (``reloc.stream.projection``).

On disk (``map.npz`` plain arrays, ``map.json`` metadata; no pickle): loaded with checks, and refused
with one clear error when it was built for another model.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property
from itertools import pairwise
from pathlib import Path

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from reloc.datasets import Dataset, Frame, Intrinsics, open_dataset
from reloc.datasets.lens import Camera, dataset_camera
from reloc.errors import RelocError, output_error
from reloc.geometry import Pose, quat_to_rotmat, skew
from reloc.log import logger, progress
from reloc.posenet.preprocess import load_rgb, shrink
from reloc.stream.local_features import (
    OPENCV_CONTRAST_THRESHOLD,
    LocalFeatureExtractor,
    LocalFeatures,
    grey,
    match,
    nearest_by_cosine,
)

MAP_ARRAYS = "map.npz"
MAP_META = "map.json"
MAP_FORMAT = "reloc-map"
MAP_VERSION = 2  # 2: observation pixels and the map images
IMAGE_JPEG_QUALITY = 95  # q85: 20 % smaller, 10 % less precise tracking by projection (rooftop:test)


class MapError(RelocError):
    """A map that is missing, unreadable, inconsistent, or built for another model."""


@dataclass(frozen=True)
class MapConfig:
    max_keypoints: int = 1024  # SIFT keypoints per image
    # SIFT's contrast threshold, for the map and its queries alike; None: chosen for the scene
    # (scene_contrast_threshold), and stored in the map
    contrast_threshold: float | None = None
    max_width: int = 640  # images are downscaled to at most this width before detection
    temporal_neighbours: int = 3  # each image is matched with the next N in time ...
    retrieval_neighbours: int = 5  # ... and with its N nearest by the model's feature
    epipolar_px: float = 2.0  # Sampson distance to the known epipolar geometry
    reprojection_px: float = 3.0  # observations farther than this from their triangulated point are dropped
    min_parallax_deg: float = 1.0  # points seen under a smaller angle have no usable depth


@dataclass
class Map:
    names: list[str]
    camera: Camera
    positions: np.ndarray  # (I, 3) camera centres of the map images
    quaternions: np.ndarray  # (I, 4)
    retrieval: np.ndarray  # (I, 2048) the model's feature of each image
    offsets: np.ndarray  # (I + 1,) observations of image i are rows offsets[i]:offsets[i+1]
    descriptors: np.ndarray  # (O, D) float16 unit rows
    point_index: np.ndarray  # (O,) row into points3D
    points3D: np.ndarray  # (P, 3)
    keypoints: np.ndarray  # (O, 2) float32 pixel of each observation in its image (at the working size)
    images: list[np.ndarray]  # per image: its grey working image, JPEG-encoded (uint8 bytes)
    info: dict = field(default_factory=dict)  # features, config, model hash, build statistics

    def image(self, i: int) -> np.ndarray:
        """Map image ``i``, grey, at the size its ``keypoints`` are in."""
        image = cv2.imdecode(self.images[i], cv2.IMREAD_GRAYSCALE)
        if image is None:  # a map written by a broken build (the file itself is checked by its zip CRCs)
            raise MapError(f"map image {self.names[i]} cannot be decoded: the map is damaged; rebuild it with "
                           "python -m reloc.map DATASET --model MODEL")
        return image

    @cached_property
    def optical_axes(self) -> np.ndarray:
        """(I, 3) the viewing direction of each map camera, in the world."""
        return np.stack([quat_to_rotmat(q)[:, 2] for q in self.quaternions])

    def cameras_near(self, pose: Pose, k: int, max_turn_deg: float) -> list[int]:
        """The ``k`` map cameras nearest to ``pose`` among those looking within ``max_turn_deg`` of its way,
        nearest first."""
        same_way = self.optical_axes @ pose.rotation[:, 2] > np.cos(np.radians(max_turn_deg))
        distance = np.where(same_way, np.linalg.norm(self.positions - pose.position, axis=1), np.inf)
        return [int(i) for i in np.argsort(distance)[:k] if np.isfinite(distance[i])]

    def rows(self, i: int) -> np.ndarray:
        """Indices of image ``i``'s observations (rows of ``descriptors`` and ``point_index``)."""
        return np.arange(self.offsets[i], self.offsets[i + 1])

    def save(self, folder: str | Path) -> Path:
        """Write atomically: the whole folder appears at once or not at all."""
        folder = Path(folder)
        folder.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
        try:
            np.savez_compressed(staging / MAP_ARRAYS, positions=self.positions, quaternions=self.quaternions,
                                retrieval=self.retrieval.astype(np.float16), offsets=self.offsets,
                                descriptors=self.descriptors.astype(np.float16), point_index=self.point_index,
                                points3D=self.points3D, distortion=self.camera.distortion,
                                keypoints=self.keypoints, image_bytes=np.concatenate(self.images),
                                image_offsets=np.cumsum([0, *map(len, self.images)]))
            meta = {"format": MAP_FORMAT, "version": MAP_VERSION, "names": self.names,
                    "intrinsics": self.camera.intrinsics.to_dict(), **self.info}
            (staging / MAP_META).write_text(json.dumps(meta, indent=1))
            if folder.exists():
                shutil.rmtree(folder)
            staging.rename(folder)
        except OSError as e:
            raise output_error(folder, e) from e
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        return folder

    @classmethod
    def load(cls, folder: str | Path, model_path: str | Path | None = None) -> Map:
        """Read a map; with ``model_path`` also check that it was built for that checkpoint."""
        folder = Path(folder)
        meta_path, arrays_path = folder / MAP_META, folder / MAP_ARRAYS
        if not meta_path.is_file() or not arrays_path.is_file():
            raise MapError(f"no map in {folder} (expected {MAP_META} and {MAP_ARRAYS}); build one with "
                           "python -m reloc.map DATASET --model MODEL")
        try:
            meta = json.loads(meta_path.read_text())
            with np.load(arrays_path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as e:  # noqa: BLE001  (bad JSON, a truncated or corrupt zip, a foreign file)
            raise MapError(f"{folder}: the map cannot be read ({type(e).__name__}: {e})") from None
        if meta.get("format") != MAP_FORMAT or meta.get("version") != MAP_VERSION:
            raise MapError(f"{folder}: not a reloc map of version {MAP_VERSION} (an older reloc's?); rebuild it "
                           "with python -m reloc.map DATASET --model MODEL")
        if model_path is not None and meta.get("model_sha256") != checkpoint_sha256(model_path):
            raise MapError(f"{folder} was built for another model than {model_path}; rebuild it with "
                           f"python -m reloc.map DATASET --model {model_path}")
        try:
            bounds = arrays["image_offsets"]
            images = [arrays["image_bytes"][a:b] for a, b in pairwise(bounds)]
            m = cls(meta.pop("names"), Camera(Intrinsics.from_dict(meta.pop("intrinsics")), arrays["distortion"]),
                    arrays["positions"], arrays["quaternions"], arrays["retrieval"].astype(np.float32),
                    arrays["offsets"], arrays["descriptors"], arrays["point_index"], arrays["points3D"],
                    arrays["keypoints"], images, meta)
        except KeyError as e:
            raise MapError(f"{folder}: the map lacks {e}") from None
        m.check(folder)
        return m

    def check(self, where: Path) -> None:
        n = len(self.names)
        ok = (len(self.offsets) == n + 1 and self.offsets[-1] == len(self.descriptors) == len(self.point_index)
              and len(self.positions) == len(self.quaternions) == len(self.retrieval) == len(self.images) == n
              and len(self.keypoints) == len(self.point_index)
              and (len(self.point_index) == 0 or int(self.point_index.max()) < len(self.points3D))
              and np.isfinite(self.points3D).all())
        if not ok:
            raise MapError(f"{where}: the map's arrays are inconsistent (a damaged file); rebuild it")

    @property
    def size_bytes(self) -> int:
        arrays = (self.retrieval, self.descriptors, self.point_index, self.points3D, self.keypoints, *self.images)
        return sum(a.nbytes for a in arrays)


# ----------------------------------------------------------------------------- building


def working_size(width: int, height: int, max_width: int) -> tuple[int, int]:
    if width <= max_width:
        return width, height
    return max_width, round(height * max_width / width)


def image_pairs(n: int, retrieval: np.ndarray, config: MapConfig) -> list[tuple[int, int]]:
    pairs = {(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + config.temporal_neighbours))}
    if n > 1 and config.retrieval_neighbours:
        nearest = nearest_by_cosine(retrieval, retrieval, config.retrieval_neighbours + 1)
        pairs |= {(min(i, int(j)), max(i, int(j))) for i in range(n) for j in nearest[i] if j != i}
    return sorted(pairs)


def sampson_distance(E: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """First-order distance of normalised correspondences x1 <-> x2 to the epipolar geometry E."""
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    Ex1, Etx2 = h1 @ E.T, h2 @ E
    num = np.einsum("ij,ij->i", h2, Ex1) ** 2
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-18))


def verified_matches(fa: LocalFeatures, fb: LocalFeatures, na: np.ndarray, nb: np.ndarray, pose_a: Pose,
                     pose_b: Pose, max_dist: float) -> np.ndarray:
    """Matches of a pair consistent with the known relative pose (``max_dist`` in normalised units)."""
    m = match(fa.descriptors, fb.descriptors)
    if len(m) == 0:
        return m
    Ra, ta = pose_a.world_to_camera()
    Rb, tb = pose_b.world_to_camera()
    R = Rb @ Ra.T
    E = skew(tb - R @ ta) @ R
    return m[sampson_distance(E, na[m[:, 0]], nb[m[:, 1]]) < max_dist]


def tracks_from_matches(offsets: np.ndarray, pair_matches: list[tuple[int, int, np.ndarray]]) -> np.ndarray:
    """Connected components of the match graph over all keypoints: component label per keypoint."""
    rows = [offsets[i] + m[:, 0] for i, _, m in pair_matches]
    cols = [offsets[j] + m[:, 1] for _, j, m in pair_matches]
    n = int(offsets[-1])
    if not rows:
        return np.arange(n)
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r)), (r, c)), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def triangulate(proj: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Batched multi-view DLT: ``proj`` (T, V, 3, 4) world-to-camera matrices, ``obs`` (T, V, 2)
    normalised coordinates; returns (T, 3) points."""
    a = obs[..., 0:1] * proj[..., 2, :] - proj[..., 0, :]
    b = obs[..., 1:2] * proj[..., 2, :] - proj[..., 1, :]
    A = np.concatenate([a, b], axis=1)
    X = np.linalg.svd(A)[2][:, -1]
    return X[:, :3] / np.where(np.abs(X[:, 3:]) < 1e-12, 1e-12, X[:, 3:])


def extrinsics(pose: Pose) -> np.ndarray:
    """The 3x4 world-to-camera matrix [R | t]."""
    R, t = pose.world_to_camera()
    return np.hstack([R, t[:, None]])


def build_points(labels: np.ndarray, image_of: np.ndarray, normalised: np.ndarray, poses: list[Pose],
                 focal: float, config: MapConfig) -> tuple[np.ndarray, np.ndarray]:
    """(point per keypoint or -1, points3D): each track of two or more keypoints in distinct images is
    triangulated; observations that reproject badly are dropped, then points with fewer than two
    observations, behind a camera or without parallax."""
    extr = np.stack([extrinsics(p) for p in poses])
    centres = np.stack([p.position for p in poses])
    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.diff(labels[order])) + 1
    groups = [g for g in np.split(order, bounds) if len(g) >= 2 and len(np.unique(image_of[g])) == len(g)]
    point_of = np.full(len(labels), -1, np.int64)
    points: list[np.ndarray] = []
    by_length: dict[int, list[np.ndarray]] = {}
    for g in groups:
        by_length.setdefault(len(g), []).append(g)
    threshold = config.reprojection_px / focal
    for length, gs in sorted(by_length.items()):
        kp = np.stack(gs)  # (T, V) keypoint rows
        P = extr[image_of[kp]]
        X = triangulate(P, normalised[kp])
        cam = np.einsum("tvij,tj->tvi", P[..., :3], X) + P[..., 3]
        depth = cam[..., 2]
        err = np.linalg.norm(cam[..., :2] / np.maximum(depth[..., None], 1e-12) - normalised[kp], axis=-1)
        good = (err < threshold) & (depth > 0)
        rays = X[:, None, :] - centres[image_of[kp]]
        rays /= np.maximum(np.linalg.norm(rays, axis=-1, keepdims=True), 1e-12)
        cos = np.einsum("tvi,tui->tvu", rays, rays)
        cos = np.where(good[:, :, None] & good[:, None, :], cos, 1.0)
        parallax = np.degrees(np.arccos(np.clip(cos.min(axis=(1, 2)), -1, 1)))
        keep = (good.sum(1) >= 2) & (parallax >= config.min_parallax_deg)
        for t in np.flatnonzero(keep):
            point_of[kp[t][good[t]]] = len(points)
            points.append(X[t])
    return point_of, np.array(points, dtype=np.float64).reshape(-1, 3)


CONTRAST_LADDER = (OPENCV_CONTRAST_THRESHOLD, 0.02, 0.01)  # tried in this order (docs/experiments.md)
LADDER_SAMPLE = 20  # training images the choice looks at


def working_image(frame: Frame, max_width: int) -> np.ndarray:
    """The frame's image at most ``max_width`` wide, as features are detected on it."""
    rgb = load_rgb(frame.image_path)
    return shrink(rgb, working_size(rgb.shape[1], rgb.shape[0], max_width))  # as frames are (working_view)


def scene_contrast_threshold(frames: list[Frame], config: MapConfig) -> tuple[float, dict[int, LocalFeatures]]:
    """The highest threshold of ``CONTRAST_LADDER`` at which the median of a sample of the training images
    fills its ``config.max_keypoints``, else the lowest: a textured scene keeps OpenCV's default (and its
    speed), a flat or dim one gets the keypoints PnP needs. Lower thresholds cost detection time (+40 % at
    0.01 on a flat scene) and found no more where the budget was already full. Also returns the sample's
    features at that threshold, by frame index, so the map does not detect them again."""
    sample = sorted(set(np.linspace(0, len(frames) - 1, min(LADDER_SAMPLE, len(frames))).astype(int).tolist()))
    images = [working_image(frames[i], config.max_width) for i in sample]
    for threshold in CONTRAST_LADDER:
        extract = LocalFeatureExtractor(config.max_keypoints, threshold)
        feats = [extract(image) for image in images]
        median = np.median([len(f) for f in feats])
        if median >= config.max_keypoints:
            break
    if threshold != CONTRAST_LADDER[0]:
        logger(__name__).info(f"map: a flat or dim scene; SIFT contrast threshold {threshold} (median "
                              f"{median:.0f} keypoints per image)")
    return threshold, dict(zip(sample, feats))


def build_map(dataset: Dataset, retrieval: np.ndarray, config: MapConfig = MapConfig(),
              model_sha256: str = "") -> Map:
    """Triangulate the map of ``dataset`` (its training split) at its known poses. ``retrieval``: the
    model's 2048-d feature of each frame, in the dataset's order."""
    t0 = time.perf_counter()
    frames = dataset.frames
    if len(frames) < 2:
        raise MapError(f"{dataset.root}: a map needs at least two images, the split has {len(frames)}")
    lens = dataset_camera(dataset)
    detected: dict[int, LocalFeatures] = {}  # the threshold's sample, detected already
    if config.contrast_threshold is None:
        threshold, detected = scene_contrast_threshold(frames, config)
        config = replace(config, contrast_threshold=threshold)
    extract = LocalFeatureExtractor(config.max_keypoints, config.contrast_threshold)
    feats, cameras, images = [], [], []
    for k, frame in enumerate(progress(frames, desc="map: features", leave=False)):
        image = working_image(frame, config.max_width)
        images.append(encoded_grey(image))
        # each image with its own camera: photo folders mix sizes and focal lengths
        own = Camera(frame.intrinsics or lens.intrinsics,
                     lens.distortion if frame.distortion is None else frame.distortion)
        cameras.append(own.at_size(image.shape[1], image.shape[0]))
        feats.append(detected[k] if k in detected else extract(image))
    normalised = [camera.normalised(f.xy) for camera, f in zip(cameras, feats)]
    t_features = time.perf_counter() - t0

    poses = [f.pose for f in frames]
    pairs = image_pairs(len(frames), retrieval, config)
    focal = float(np.median([0.5 * (c.intrinsics.fx + c.intrinsics.fy) for c in cameras]))  # for px bounds
    pair_matches = []
    for i, j in progress(pairs, desc="map: matching", leave=False):
        m = verified_matches(feats[i], feats[j], normalised[i], normalised[j], poses[i], poses[j],
                             config.epipolar_px / focal)
        if len(m):
            pair_matches.append((i, j, m))
    t_matching = time.perf_counter() - t0 - t_features

    offsets = np.concatenate([[0], np.cumsum([len(f) for f in feats])])
    labels = tracks_from_matches(offsets, pair_matches)
    image_of = np.repeat(np.arange(len(feats)), np.diff(offsets))
    point_of, points = build_points(labels, image_of, np.concatenate(normalised), poses, focal, config)
    descriptors = np.concatenate([f.descriptors for f in feats])
    keypoints = np.concatenate([f.xy for f in feats])
    kept = point_of >= 0
    new_offsets = np.concatenate([[0], np.cumsum(kept)])[offsets]  # kept rows before each image's first
    info = {"model_sha256": model_sha256, "dataset": str(dataset.root), "split": dataset.split,
            "config": asdict(config), "n_pairs": len(pairs), "n_points3D": len(points),
            "n_observations": int(kept.sum()),
            "points_per_image_median": float(np.median(np.diff(new_offsets))),
            "seconds": {"features": round(t_features, 2), "matching": round(t_matching, 2),
                        "triangulation": round(time.perf_counter() - t0 - t_features - t_matching, 2)}}
    return Map([f.name for f in frames], cameras[0], np.stack([p.position for p in poses]),
               np.stack([p.quaternion for p in poses]), np.asarray(retrieval, np.float32), new_offsets,
               descriptors[kept].astype(np.float16), point_of[kept].astype(np.int32), points,
               keypoints[kept].astype(np.float32), images, info)


def encoded_grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.imencode(".jpg", grey(rgb), [cv2.IMWRITE_JPEG_QUALITY, IMAGE_JPEG_QUALITY])[1].ravel()


def is_current_map(folder: str | Path) -> bool:
    """Whether ``folder`` holds a map of this version (without reading its arrays)."""
    try:
        meta = json.loads((Path(folder) / MAP_META).read_text())
    except (OSError, ValueError):
        return False
    return meta.get("format") == MAP_FORMAT and meta.get("version") == MAP_VERSION


def checkpoint_sha256(model_path: str | Path) -> str:
    from reloc.posenet.checkpoint import file_sha256  # torch only when a model is involved

    return file_sha256(model_path)


def map_folder_for(model_path: str | Path) -> Path:
    """Where a model's map lives by default: ``map/`` beside ``model.pt``."""
    return Path(model_path).parent / "map"


def build_map_for_model(dataset_path: str | Path, model_path: str | Path, out: str | Path | None = None,
                        config: MapConfig = MapConfig()) -> Path:
    """Build and save the map of the frames the checkpoint at ``model_path`` learned from."""
    from reloc.posenet.checkpoint import load_checkpoint  # torch only when a model is involved
    from reloc.posenet.predict import Predictor

    ckpt = load_checkpoint(model_path)
    dataset = open_dataset(dataset_path, ckpt.train_split)
    retrieval = ckpt.train_features  # computed at the end of training, in the train split's order
    if retrieval is None or len(retrieval) != len(dataset.frames):
        predictor = Predictor.from_checkpoint(ckpt)
        retrieval = np.stack([p.feature for f in progress(dataset.frames, desc="map: retrieval features",
                                                          leave=False)
                              for p in predictor.predict([load_rgb(f.image_path)])])
    the_map = build_map(dataset, retrieval, config, checkpoint_sha256(model_path))
    return the_map.save(out or map_folder_for(model_path))


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file())


