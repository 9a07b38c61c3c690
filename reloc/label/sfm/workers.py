"""Feature extraction and matching on every core, with exactly the result of one.

COLMAP's own threads make its results depend on which thread finishes first (with two, the same input gave
poses 1e-3 units apart under load: docs/experiments.md), so each stage runs in worker processes of one
thread each instead. A stage is cut into the same chunks whatever the number of workers (16 images, or
the pairs in eight); each chunk is one COLMAP call on a copy of the database that the worker keeps, and
every call starts from the same seeds, so a chunk gives the same keypoints and matches in any worker (and
a pair the same matches in any chunk: tests/label/test_label.py). The parent then
copies each chunk's results into the database in chunk order:

    database ──copy per worker──► worker 1: chunks 1, 3, ...   worker 2: chunks 2, 4, ...
             ◄──results of chunk 1, 2, 3, ... (keypoints + descriptors, or matches + two-view geometry)
"""

from __future__ import annotations

import multiprocessing
import os
import shutil
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from reloc.colmap import load_pycolmap

_worker_database: Path | None = None  # in a worker process: its copy of the database


def worker_count(requested: int, chunks: int) -> int:
    """``requested`` workers (0: one per core), at most one per chunk."""
    return max(1, min(requested or os.cpu_count() or 1, chunks))


def _start_worker(database: Path, work_dir: Path) -> None:
    global _worker_database
    _worker_database = Path(work_dir) / f"worker_{os.getpid()}.db"
    shutil.copy(database, _worker_database)


def _run_chunk(task: Callable, chunk: Sequence, args: tuple) -> tuple[Path, Sequence]:
    task(_worker_database, chunk, *args)
    return _worker_database, chunk


def run_chunks(task: Callable, chunks: Sequence[Sequence], database: Path, work_dir: Path, workers: int,
               copy_back: Callable, args: tuple = (), progress: Callable[[int], None] | None = None) -> None:
    """``task(database, chunk, *args)`` for every chunk: in this process on ``database`` itself with one
    worker, else in ``workers`` processes on their own copies, ``copy_back(source_db, target_db, chunk)``
    then moving each chunk's results into ``database`` in chunk order. ``task`` and ``copy_back`` are
    module-level functions (they travel to the workers by name)."""
    if workers <= 1:
        for chunk in chunks:
            task(database, chunk, *args)
            if progress:
                progress(len(chunk))
        return
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    context = multiprocessing.get_context("spawn")  # a fork would inherit this process's COLMAP state
    done: dict[int, Path] = {}
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_start_worker,
                                 initargs=(database, work_dir)) as pool:
            futures = [pool.submit(_run_chunk, task, chunk, args) for chunk in chunks]
            for k, future in enumerate(futures):
                done[k], _ = future.result()
                if progress:
                    progress(len(chunks[k]))
        pycolmap = load_pycolmap()
        with pycolmap.Database.open(str(database)) as target:
            opened: dict[Path, object] = {}
            try:
                for k, chunk in enumerate(chunks):
                    if done[k] not in opened:
                        opened[done[k]] = pycolmap.Database.open(str(done[k]))
                    copy_back(opened[done[k]], target, chunk)
            finally:
                for db in opened.values():
                    db.close()
    finally:
        for path in work_dir.glob("worker_*.db"):
            path.unlink()
