"""Writing an output so that a reader never sees half of it: a temporary file beside it, renamed into place;
a failed write removes the temporary file and is one ``OutputError`` naming the path and the cause."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from reloc.errors import output_error


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write to a temporary file and rename: an interrupted run never leaves a half-written output."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)  # mkstemp makes it private; an output file is not
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise output_error(path, e) from e
    return path


def save_figure(fig, path: str | Path, dpi: int) -> Path:
    """Save a matplotlib figure as ``path`` (its format from the suffix) whole or not at all, and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except OSError as e:
        raise output_error(path, e) from e
    finally:
        plt.close(fig)
        Path(tmp).unlink(missing_ok=True)
    return path
