"""Video or photos of a place -> a dataset folder with a camera pose per frame.

pipeline.py (``label``: the stages in order, the report; its command line is ``python -m reloc.label``)
uses keyframes.py (frames from a video or folder), sfm/ (pycolmap stages: features, pairs, retrieval,
matching, mapping and registration, database copies), sequence.py (time-order checks of the poses alone)
and neighbours.py (a model against the matches of frames near in time).
"""
