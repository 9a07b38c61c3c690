"""Robustness runs: seeded corruptions (``corruptions``), corrupted clips (``make``), the SIFT + PnP peer
(``peer``) and the table that compares it with PoseNet (``evaluate``, ``report``); CLI in ``__main__``."""
