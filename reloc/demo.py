"""The no-argument demo of ``python -m reloc.run``: everything it needs is made here, nothing is read from
outside the package.

1. reloc.synthetic.scene renders a textured room: a nerfstudio dataset (train + test views), the test trajectory as a
   video and its ground truth (TUM);
2. reloc.train fits a small PoseNet on the train views (about two minutes on two CPU cores);
   both are cached under the user's cache directory, so the second run starts streaming at once;
3. ``python -m reloc.run`` (reloc.run) streams the test video as any source, with its truth: refined against
   the model's map (built beside it by reloc.train), filtered, into recordings/demo.rrd (DEMO_RECORDING);
   every stream option (--live, --spawn, --summary, ...) applies.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

from reloc.log import logger
from reloc.posenet.checkpoint import CheckpointError, load_checkpoint
from reloc.posenet.trainer import TrainConfig, train
from reloc.stream.map_store import build_map_for_model, is_current_map, map_folder_for
from reloc.synthetic import scene as synth

# Small inputs and a frozen first half of the backbone: the model trains in minutes on a laptop CPU.
# The affine head and no synthetic turns: the settings the demo's README numbers were measured with
# (the rooftop defaults need their 90 epochs to pay off). Mixed precision only where the device computes it natively.
DEMO_TRAIN = TrainConfig(epochs=25, batch_size=16, short_side=128, crop_size=112, freeze=8,
                         val_every=0, jitter=0.1, head="affine", view_rotation=0.0)
DEMO_RECORDING = Path("recordings/demo.rrd")
log = logger(__name__)


def cache_dir() -> Path:
    """$RELOC_CACHE_DIR, else $XDG_CACHE_HOME/reloc, else ~/.cache/reloc."""
    if os.environ.get("RELOC_CACHE_DIR"):
        return Path(os.environ["RELOC_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "reloc"


def demo_dir() -> Path:
    return cache_dir() / f"demo-v{synth.VERSION}"


def prepare(config: TrainConfig = DEMO_TRAIN, scene_step: int = 1,
            scene_size: tuple[int, int] = (synth.WIDTH, synth.HEIGHT)) -> tuple[Path, Path]:
    """The demo's dataset folder and model, made (once) under the cache directory
    (``config``, ``scene_step`` / ``scene_size``: a smaller model and scene, for tests)."""
    folder = demo_dir()
    scene, model = folder / "scene", folder / "model" / "model.pt"
    if not (scene / "transforms.json").is_file() or not (scene / "test_groundtruth.txt").is_file():
        log.info(f"rendering the synthetic scene into {scene} ...")
        tmp = folder / "scene.partial"
        shutil.rmtree(tmp, ignore_errors=True)
        synth.write_demo_dataset(tmp, scene_step, scene_size)
        shutil.rmtree(scene, ignore_errors=True)
        tmp.rename(scene)
    if not _usable(model):
        log.info(f"training the demo model into {model.parent} (once; a few minutes on a CPU) ...")
        t0 = time.perf_counter()
        train(scene, model.parent, config, val_split=None)
        log.info(f"trained in {time.perf_counter() - t0:.0f} s")
    if not is_current_map(map_folder_for(model)):  # a cache from before maps were built, or of an older map
        build_map_for_model(scene, model)
    return scene, model


def _usable(model: Path) -> bool:
    try:
        ckpt = load_checkpoint(model)
    except CheckpointError:
        return False
    return ckpt.train_features is not None  # written only when training finished
