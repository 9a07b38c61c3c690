"""reloc: real-time camera relocalization (PoseNet) with Rerun recordings."""

__version__ = "0.1.0"
