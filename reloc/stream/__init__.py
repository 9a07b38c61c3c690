"""Streaming relocalization: frame sources, the per-frame loop and its stage timing, summaries.

source (sources.py) -> reader thread (prefetch.py: decode -> preprocess -> model, one frame ahead) ->
StreamLoop (loop.py: refine -> filter -> Recorder) -> StreamResult -> summary.py (JSON summary, console
text) and tum.py (trajectory files).
"""

from reloc.stream.loop import FrameRecord, StreamLoop, StreamResult
from reloc.stream.sources import Source, SourceError, SourceFrame, open_source

__all__ = ["FrameRecord", "Source", "SourceError", "SourceFrame", "StreamLoop", "StreamResult", "open_source"]
