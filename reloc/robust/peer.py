"""The structure-based peer: a SIFT map of the training frames at their known poses, and SIFT + PnP
localization of a query against it (the classic pipeline a user would pick instead of PoseNet).

Map (``build_map``), all with pycolmap:
  1. SIFT features of every training image (the same extractor the queries use);
  2. matching of each image with its temporal neighbours and its nearest images by a global
     descriptor, with COLMAP's geometric verification;
  3. triangulation of the matches with the KNOWN poses (poses stay fixed: the map lives in the
     dataset's frame and units);
  4. a compact query-time map: for every training image, the descriptors of its keypoints that
     have a 3D point, and the 3D points themselves (``map.npz``), plus the COLMAP model (``sparse/``).

Query (``SiftLocalizer.localize``): SIFT features -> the k training images nearest by the global
descriptor -> descriptor matching against their triangulated keypoints -> 2D-3D correspondences ->
LO-RANSAC P3P + non-linear refinement (``pycolmap.estimate_and_refine_absolute_pose``). A query with
too few inliers is "not registered" and has no pose.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from reloc.datasets import Dataset, Intrinsics
from reloc.geometry import Pose, pose_from_world_to_camera, pose_to_colmap
from reloc.preprocess import load_rgb

MAP_FILE = "map.npz"
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class PeerConfig:
    max_features: int = 4096  # SIFT keypoints per image (480x270 frames give ~1-2k)
    temporal_neighbours: int = 3  # map pairs: each training image with the next N in name order...
    retrieval_neighbours: int = 5  # ...and with its N nearest by the global descriptor
    query_neighbours: int = 6  # training images matched against each query
    ransac_max_error: float = 8.0  # px
    min_inliers: int = 20  # fewer PnP inliers than this: the query is not registered
    num_threads: int = 2

    def to_dict(self) -> dict:
        return asdict(self)

    def map_settings(self) -> dict:
        """The settings a built map depends on (the others only change how queries are answered)."""
        return {k: getattr(self, k) for k in ("max_features", "temporal_neighbours", "retrieval_neighbours")}


# ----------------------------------------------------------------------------- cameras
@dataclass(frozen=True)
class CameraModel:
    """A COLMAP camera: PINHOLE (fx, fy, cx, cy) or OPENCV (+ k1, k2, p1, p2)."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def pycolmap(self):
        return pycolmap.Camera(
            model=self.model, width=self.width, height=self.height, params=list(self.params)
        )

    def scaled_to(self, width: int, height: int) -> CameraModel:
        """Same lens at another image size (distortion is in normalised coordinates: unchanged)."""
        sx, sy = width / self.width, height / self.height
        fx, fy, cx, cy, *dist = self.params
        return CameraModel(self.model, width, height, (fx * sx, fy * sy, cx * sx, cy * sy, *dist))

    @classmethod
    def from_intrinsics(cls, intr: Intrinsics, distortion: tuple[float, ...] = ()) -> CameraModel:
        pinhole = (intr.fx, intr.fy, intr.cx, intr.cy)
        if any(distortion):
            return cls("OPENCV", intr.width, intr.height, (*pinhole, *distortion))
        return cls("PINHOLE", intr.width, intr.height, pinhole)


def dataset_distortion(dataset: Dataset) -> tuple[float, ...]:
    """OPENCV (k1, k2, p1, p2) of a nerfstudio dataset; reloc's Intrinsics carries no distortion."""
    if dataset.format != "nerfstudio":
        return ()
    meta = json.loads((dataset.root / "transforms.json").read_text())
    return tuple(float(meta.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2"))


def dataset_camera(dataset: Dataset) -> CameraModel:
    if dataset.intrinsics is None:
        raise ValueError(f"{dataset.root}: the SIFT peer needs intrinsics and the dataset has none")
    return CameraModel.from_intrinsics(dataset.intrinsics, dataset_distortion(dataset))


# ----------------------------------------------------------------------------- global descriptors
def thumbnail_descriptor(rgb: np.ndarray) -> np.ndarray:
    """A simple global descriptor: a 32x18 grey thumbnail, zero-mean and unit-norm (tiny images)."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    small = cv2.resize(grey, (32, 18), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
    small -= small.mean()
    return small / max(float(np.linalg.norm(small)), 1e-6)


def nearest_by_descriptor(query: np.ndarray, database: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k database rows with the highest cosine similarity to ``query`` (best first)."""
    db = database / np.maximum(np.linalg.norm(database, axis=1, keepdims=True), 1e-12)
    q = query / max(float(np.linalg.norm(query)), 1e-12)
    return np.argsort(-(db @ q), kind="stable")[:k]


# ----------------------------------------------------------------------------- SIFT
def _quiet_colmap() -> None:
    pycolmap.logging.minloglevel = pycolmap.logging.WARNING  # COLMAP logs every image at INFO


def grey(rgb: np.ndarray) -> np.ndarray:
    """COLMAP's SIFT works on one channel."""
    return np.ascontiguousarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))


def sift_extractor(config: PeerConfig):
    _quiet_colmap()
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = config.num_threads
    options.sift.max_num_features = config.max_features
    return pycolmap.FeatureExtractor.create(options, device=pycolmap.Device.cpu)


def sift_matcher(config: PeerConfig):
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = config.num_threads
    return pycolmap.FeatureMatcher.create(options, device=pycolmap.Device.cpu)


def map_pairs(n_images: int, descriptors: np.ndarray, config: PeerConfig) -> list[tuple[int, int]]:
    """Image pairs to match for the map: temporal neighbours plus nearest by global descriptor."""
    pairs = set()
    for i in range(n_images):
        for j in range(i + 1, min(n_images, i + 1 + config.temporal_neighbours)):
            pairs.add((i, j))
        for j in nearest_by_descriptor(descriptors[i], descriptors, config.retrieval_neighbours + 1):
            if j != i:
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


# ----------------------------------------------------------------------------- the map
@dataclass
class SiftMap:
    """What a query needs: per training image, the descriptors of its triangulated keypoints and the
    index of their 3D point; the 3D points; the global descriptors for retrieval; the camera."""

    names: list[str]
    camera: CameraModel
    global_descriptors: np.ndarray  # (n_images, D) float32
    offsets: np.ndarray  # (n_images + 1,) rows of image i are offsets[i]:offsets[i+1]
    point_index: np.ndarray  # (n_observations,) int32 row into points3D
    descriptors: np.ndarray  # (n_observations, 128) uint8
    points3D: np.ndarray  # (n_points, 3) float64
    info: dict = field(default_factory=dict)

    def image_rows(self, i: int) -> slice:
        return slice(int(self.offsets[i]), int(self.offsets[i + 1]))

    @property
    def nbytes(self) -> int:
        """Memory of the arrays a localizer holds (RAM footprint of the map)."""
        return sum(
            a.nbytes
            for a in (
                self.global_descriptors,
                self.offsets,
                self.point_index,
                self.descriptors,
                self.points3D,
            )
        )

    def save(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            folder / MAP_FILE,
            global_descriptors=self.global_descriptors,
            offsets=self.offsets,
            point_index=self.point_index,
            descriptors=self.descriptors,
            points3D=self.points3D,
        )
        manifest = {"names": self.names, "camera": asdict(self.camera), **self.info}
        (folder / MANIFEST).write_text(json.dumps(manifest, indent=1))

    @classmethod
    def load(cls, folder: str | Path) -> SiftMap:
        folder = Path(folder)
        if not (folder / MAP_FILE).is_file() or not (folder / MANIFEST).is_file():
            raise FileNotFoundError(f"no SIFT map in {folder} (expected {MAP_FILE} and {MANIFEST})")
        manifest = json.loads((folder / MANIFEST).read_text())
        arrays = np.load(folder / MAP_FILE)
        cam = manifest.pop("camera")
        camera = CameraModel(cam["model"], int(cam["width"]), int(cam["height"]), tuple(cam["params"]))
        return cls(
            manifest.pop("names"),
            camera,
            arrays["global_descriptors"],
            arrays["offsets"],
            arrays["point_index"],
            arrays["descriptors"],
            arrays["points3D"],
            manifest,
        )


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file())


def _write_pairs(path: Path, names: list[str], pairs: list[tuple[int, int]]) -> None:
    path.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))


def _reconstruction_with_known_poses(db, frames_by_name: dict):
    """A pycolmap Reconstruction holding the database's cameras and images at the known poses."""
    rec = pycolmap.Reconstruction()
    for camera in db.read_all_cameras():
        rec.add_camera_with_trivial_rig(camera)
    for image in db.read_all_images():
        q_wxyz, t = pose_to_colmap(frames_by_name[image.name].pose)
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(np.r_[q_wxyz[1:], q_wxyz[:1]]), t)
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image.image_id),
            cam_from_world,
        )
    return rec


def build_map(
    train: Dataset,
    out_dir: str | Path,
    global_descriptors: np.ndarray | None = None,
    config: PeerConfig = PeerConfig(),
    retrieval: str = "thumbnail",
    quiet: bool = False,
) -> SiftMap:
    """Triangulate a SIFT map of ``train`` at its known poses and save it to ``out_dir``.

    ``global_descriptors`` (one row per training frame, e.g. PoseNet's 2048-d features) choose the map's
    matching pairs and the query's neighbours; by default a thumbnail descriptor is used."""
    _quiet_colmap()
    out_dir = Path(out_dir)
    camera = dataset_camera(train)
    frames = train.frames
    names = [f.name for f in frames]
    t0 = time.perf_counter()
    images = [load_rgb(f.image_path) for f in frames]
    if global_descriptors is None:
        global_descriptors = np.stack([thumbnail_descriptor(im) for im in images])
    global_descriptors = np.asarray(global_descriptors, dtype=np.float32)

    work = Path(tempfile.mkdtemp(prefix="sift_map_"))
    try:
        db_path = work / "database.db"
        reader = pycolmap.ImageReaderOptions(
            camera_model=camera.model, camera_params=",".join(f"{p!r}" for p in camera.params)
        )
        pycolmap.Database.open(db_path).close()  # import_images wants an existing database
        pycolmap.import_images(db_path, train.root, pycolmap.CameraMode.SINGLE, names, reader)
        extractor = sift_extractor(config)
        descriptors: dict[str, np.ndarray] = {}
        with pycolmap.Database.open(db_path) as db:
            ids = {im.name: im.image_id for im in db.read_all_images()}
            for name, rgb in tqdm(list(zip(names, images)), desc="map: SIFT", disable=quiet, leave=False):
                keypoints, desc = extractor.extract_from_uint8_array(grey(rgb))
                db.write_keypoints(ids[name], pycolmap.keypoints_to_matrix(keypoints))
                db.write_descriptors(ids[name], desc)
                descriptors[name] = np.asarray(desc.data, dtype=np.uint8)
        t_features = time.perf_counter() - t0

        pairs = map_pairs(len(names), global_descriptors, config)
        _write_pairs(work / "pairs.txt", names, pairs)
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = config.num_threads
        if not quiet:
            print(f"map: matching {len(pairs)} image pairs", flush=True)
        pycolmap.match_image_pairs(
            db_path,
            matching,
            pycolmap.ImportedPairingOptions(match_list_path=work / "pairs.txt"),
            device=pycolmap.Device.cpu,
        )
        t_matching = time.perf_counter() - t0 - t_features

        with pycolmap.Database.open(db_path) as db:
            rec = _reconstruction_with_known_poses(db, {f.name: f for f in frames})
        (work / "triangulated").mkdir()
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = config.num_threads
        rec = pycolmap.triangulate_points(rec, db_path, train.root, work / "triangulated", options=options)
        t_triangulation = time.perf_counter() - t0 - t_features - t_matching

        sift_map = _compact_map(rec, names, descriptors, camera, global_descriptors)
        sift_map.info = {
            "dataset": str(train.root),
            "split": train.split,
            "retrieval": retrieval,
            "config": config.to_dict(),
            "n_pairs": len(pairs),
            "n_points3D": len(sift_map.points3D),
            "n_observations": len(sift_map.point_index),
            "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
            "seconds": {"features": t_features, "matching": t_matching, "triangulation": t_triangulation},
        }
        staging = Path(
            tempfile.mkdtemp(prefix=".sift_map_", dir=out_dir.parent if out_dir.parent.exists() else None)
        )
        sift_map.save(staging)
        rec.write_binary(str(_mkdir(staging / "sparse")))
        if out_dir.exists():
            shutil.rmtree(out_dir)
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(staging), str(out_dir))  # whole map appears at once: never half-written
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return sift_map


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def _compact_map(
    rec,
    names: list[str],
    descriptors: dict[str, np.ndarray],
    camera: CameraModel,
    global_descriptors: np.ndarray,
) -> SiftMap:
    point_ids = sorted(rec.points3D.keys())
    row_of_point = {pid: r for r, pid in enumerate(point_ids)}
    points = np.array([rec.points3D[pid].xyz for pid in point_ids], dtype=np.float64).reshape(-1, 3)
    by_name = {im.name: im for im in rec.images.values()}
    offsets, rows, descs = [0], [], []
    for name in names:
        image = by_name.get(name)
        idx = (
            []
            if image is None
            else [(k, row_of_point[p.point3D_id]) for k, p in enumerate(image.points2D) if p.has_point3D()]
        )
        if idx:
            kp_idx, prow = np.array(idx).T
            rows.append(prow.astype(np.int32))
            descs.append(descriptors[name][kp_idx])
        offsets.append(offsets[-1] + len(idx))
    return SiftMap(
        names,
        camera,
        global_descriptors,
        np.array(offsets, dtype=np.int64),
        np.concatenate(rows) if rows else np.zeros(0, np.int32),
        np.concatenate(descs) if descs else np.zeros((0, 128), np.uint8),
        points,
    )


# ----------------------------------------------------------------------------- localization
@dataclass
class PeerResult:
    pose: Pose | None  # None: not registered
    num_matches: int
    num_inliers: int
    seconds: float  # wall time
    cpu_seconds: float  # CPU time of the process (all threads): not inflated by other work on the machine

    @property
    def registered(self) -> bool:
        return self.pose is not None


class SiftLocalizer:
    def __init__(self, sift_map: SiftMap, config: PeerConfig = PeerConfig()):
        self.map = sift_map
        self.config = config
        self.extractor = sift_extractor(config)
        self.matcher = sift_matcher(config)
        # Per-image descriptor blocks wrapped once, so a query only pays for matching.
        self._blocks = [
            pycolmap.FeatureDescriptors(
                pycolmap.FeatureExtractorType.SIFT,
                np.ascontiguousarray(sift_map.descriptors[sift_map.image_rows(i)]),
            )
            for i in range(len(sift_map.names))
        ]
        self._empty_keypoints = pycolmap.FeatureKeypoints()

    def correspondences(self, rgb: np.ndarray, neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """2D keypoints of the query and the 3D map points they match, over the given training images."""
        keypoints, descriptors = self.extractor.extract_from_uint8_array(grey(rgb))
        xy = pycolmap_keypoint_xy(keypoints)
        p2d, p3d = [], []
        for i in neighbours:
            if len(self.map.descriptors[self.map.image_rows(int(i))]) == 0 or len(xy) == 0:
                continue
            m = self.matcher.match(
                self._empty_keypoints, descriptors, self._empty_keypoints, self._blocks[int(i)]
            )
            if len(m) == 0:
                continue
            rows = self.map.point_index[self.map.image_rows(int(i))][m[:, 1]]
            p2d.append(xy[m[:, 0]])
            p3d.append(self.map.points3D[rows])
        if not p2d:
            return np.zeros((0, 2)), np.zeros((0, 3))
        return np.concatenate(p2d).astype(np.float64), np.concatenate(p3d)

    def localize(
        self, rgb: np.ndarray, global_descriptor: np.ndarray | None = None, camera: CameraModel | None = None
    ) -> PeerResult:
        """Pose of one RGB query. ``camera``: the query's camera (default: the map's, at the query's size)."""
        t0, c0 = time.perf_counter(), time.process_time()
        h, w = rgb.shape[:2]
        camera = camera or self.map.camera.scaled_to(w, h)
        g = thumbnail_descriptor(rgb) if global_descriptor is None else global_descriptor
        neighbours = nearest_by_descriptor(
            np.asarray(g, np.float32), self.map.global_descriptors, self.config.query_neighbours
        )
        p2d, p3d = self.correspondences(rgb, neighbours)
        pose, inliers = None, 0
        if len(p2d) >= max(4, self.config.min_inliers):
            estimation = pycolmap.AbsolutePoseEstimationOptions()
            estimation.ransac.max_error = self.config.ransac_max_error
            estimation.ransac.random_seed = 0  # reproducible runs
            answer = pycolmap.estimate_and_refine_absolute_pose(p2d, p3d, camera.pycolmap(), estimation)
            if answer is not None:
                inliers = int(answer["num_inliers"])
                if inliers >= self.config.min_inliers:
                    m = answer["cam_from_world"].matrix()
                    pose = pose_from_world_to_camera(m[:, :3], m[:, 3])
        return PeerResult(pose, len(p2d), inliers, time.perf_counter() - t0, time.process_time() - c0)


def pycolmap_keypoint_xy(keypoints) -> np.ndarray:
    if len(keypoints) == 0:
        return np.zeros((0, 2))
    return pycolmap.keypoints_to_matrix(keypoints)[:, :2].astype(np.float64)
