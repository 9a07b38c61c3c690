"""Robustness runs: seeded corruptions (``corruptions``), corrupted clips (``make``, ``grid``), the table that
compares PoseNet with a SIFT + PnP peer (the stream's map localiser) on them (``evaluate``, ``report``);
CLI in ``__main__``."""
