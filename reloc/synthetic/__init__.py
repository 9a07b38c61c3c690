"""Synthetic scenes with exact poses: scene.py (a textured room, its renders, datasets and videos: the
demo's and the tests' data) and orbit.py (an object orbited by a camera, for labelling tests)."""
