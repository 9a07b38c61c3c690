"""The one base class of the errors a user can act on (bad input, option, data or output).

``reloc.cli.run_main`` turns a ``RelocError`` (and an ``OSError``: a missing file, a full disk, a folder
without write permission, which names its path and cause) into one ``error:`` line and exit code 2;
anything else is a bug and keeps its traceback in a log file.
"""

from __future__ import annotations

import contextlib
import shutil
from pathlib import Path


class RelocError(Exception):
    """An expected failure; its message names what is wrong and, where there is one, the path."""


class ConfigError(RelocError, ValueError):
    """An option or configuration value that is not allowed (also a ValueError, as for any bad value)."""


class OutputError(RelocError):
    """An output could not be written (no space left, no permission, its folder gone): names path and cause."""


def output_error(path: str | Path, error: BaseException) -> OutputError:
    """The one-line error for a failed write of ``path``; the caller has removed what was half written."""
    return OutputError(f"cannot write {path}: {why_unwritable(Path(path), error)}")


# Below this much free space a writer's failure is taken for a full disk (writers such as torch.save and
# Rerun's file writer raise a RuntimeError without the OSError's reason).
NEARLY_FULL_BYTES = 2**20


def free_bytes(path: str | Path) -> int | None:
    """Bytes free to this user on the disk of ``path`` (its nearest existing folder); None if unknown."""
    path = Path(path)
    folder = next((p for p in (path, *path.parents) if p.exists()), None)
    if folder is None:
        return None
    with contextlib.suppress(OSError):
        return shutil.disk_usage(folder).free
    return None


def disk_nearly_full(path: str | Path) -> bool:
    free = free_bytes(path)
    return free is not None and free < NEARLY_FULL_BYTES


def why_unwritable(path: Path, error: BaseException) -> str:
    """An OSError's own reason, or for writers that hide it the disk's state."""
    if isinstance(error, OSError) and error.strerror:
        return error.strerror[0].lower() + error.strerror[1:]
    free = free_bytes(path)
    if free is not None and free < NEARLY_FULL_BYTES:
        return f"no space left on device ({free / 2**10:.0f} KiB free)"
    return f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}".rstrip(": ")
