"""Streaming relocalization: frame sources, the per-frame loop and its stage timing, summaries.

source (sources.py, read ahead by prefetch.py) -> StreamLoop (loop.py: preprocess -> model -> filter ->
Recorder) -> StreamResult -> summary.py (JSON summary, console text) and tum.py (trajectory files).
"""

from reloc.stream.loop import FrameRecord, StreamLoop, StreamResult
from reloc.stream.sources import Source, SourceError, SourceFrame, open_source

__all__ = ["FrameRecord", "Source", "SourceError", "SourceFrame", "StreamLoop", "StreamResult", "open_source"]
