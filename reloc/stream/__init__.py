"""Streaming relocalization: a model and its map -> a pose for every frame of a source.

relocalize.py (``run``, ``report``: the entry point behind ``python -m reloc.run``) wires
sources.py (video, images, dataset split, camera) -> prefetch.py (reader thread: decode -> preprocess ->
model, one frame ahead) -> loop.py (StreamLoop: refine.py's map localisation and tracking against
map_store.py's map, local_features.py -> pose_filter.py's Kalman filter -> recording.py's Rerun
recording) -> summary.py (JSON summary, console text) and tum.py (trajectory files).
"""
