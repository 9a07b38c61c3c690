"""PoseNet: a convnet regressing a camera pose from one image.

network.py (backbones/ + pose heads) is trained by trainer.py (augment.py, losses.py; the command line is
``python -m reloc.train``) into a checkpoint.py file; preprocess.py turns images into its input;
predict.py runs it (eager torch or ONNX Runtime via export.py) for evaluate.py, the stream and the
robustness study.
"""
