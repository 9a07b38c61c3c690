"""Read the next items of an iterable in a background thread while the current one is processed.

The stream reads its frames and runs the model on them this way: decoding (PyAV, OpenCV) and inference
(ONNX Runtime, torch) release the GIL, so on two cores they overlap with refinement and recording.
The queue is short: a slow pipeline makes the reader wait instead of filling memory.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator

_END = object()


class Prefetcher:
    def __init__(self, frames: Iterable, depth: int = 4):
        self._frames = frames
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="reloc-source", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for item in self._frames:
                if not self._put(item):
                    return
        except BaseException as e:  # noqa: BLE001  (handed to the consumer, which raises it in its thread)
            self._put(e)
        self._put(_END)

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def __iter__(self) -> Iterator:
        while True:
            item = self._queue.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def close(self) -> None:
        """Stop the reader (it finishes the frame it is decoding) and wait for it."""
        self._stop.set()
        self._thread.join(timeout=5)
