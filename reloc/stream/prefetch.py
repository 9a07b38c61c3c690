"""Read the next items of an iterable in a background thread while the current one is processed.

Offline (``Prefetcher``) the stream reads its frames and runs the model on them this way: decoding (PyAV,
OpenCV) and inference (ONNX Runtime, torch) release the GIL, so on two cores they overlap with refinement
and recording. The queue is short: a slow pipeline makes the reader wait instead of filling memory.

Live (``NewestOnly``) the reader does not wait: frames come at the source's pace and only the newest is
kept, so a frame the loop has not taken when the next one arrives is dropped (and counted), as a camera
driver drops the frames a slow application does not read.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator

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


class NewestOnly:
    """The newest item of ``items`` (read in a background thread at their own pace); the ones replaced
    before the consumer took them are in ``dropped``, as ``describe(item)`` (keep no pixels)."""

    def __init__(self, items: Iterable, describe: Callable = lambda item: item):
        self._items, self._describe = items, describe
        self._ready = threading.Condition()
        self._newest, self._finished = _END, False
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self.dropped: list = []
        self._thread = threading.Thread(target=self._run, name="reloc-live-source", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for item in self._items:
                if self._stop.is_set():
                    return
                with self._ready:
                    if self._newest is not _END:
                        self.dropped.append(self._describe(self._newest))
                    self._newest = item
                    self._ready.notify()
        except BaseException as e:  # noqa: BLE001  (handed to the consumer, which raises it in its thread)
            self._error = e
        finally:
            with self._ready:
                self._finished = True
                self._ready.notify()

    def __iter__(self) -> Iterator:
        while True:
            with self._ready:
                while self._newest is _END and not self._finished:
                    self._ready.wait(0.1)
                item, self._newest = self._newest, _END
            if item is not _END:
                yield item
            elif self._error is not None:
                raise self._error
            else:
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
