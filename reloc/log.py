"""reloc's messages and progress bars: one logger, set up once by the command line.

Library code says what it is doing with ``logger(__name__).info(...)``, warns with ``.warning(...)`` and
shows long work with ``progress(...)``; whether any of it is shown is the caller's choice, not a
parameter threaded through every call:

    python -m reloc.X ...            info and progress bars on stderr (``--quiet``: warnings only)
    import reloc ...                 warnings only (Python's default), until the program calls
                                     ``reloc.log.configure()`` or sets up ``logging`` itself

Progress bars show exactly when the "reloc" logger would show an info message.
"""

from __future__ import annotations

import logging
import sys

from tqdm import tqdm

ROOT = "reloc"


def logger(name: str = ROOT) -> logging.Logger:
    return logging.getLogger(name)


class _TqdmSafeHandler(logging.Handler):
    """Writes to the current ``sys.stderr`` (not the one at set-up: tests and notebooks swap it) through
    tqdm, so a message printed while a bar is drawn does not tear the bar."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # noqa: BLE001  (logging's contract: a failed message never raises)
            self.handleError(record)


def configure(quiet: bool = False) -> None:
    """What a command calls first: messages (plain, no level prefix but for warnings) and progress bars
    on stderr; with ``quiet``, warnings and errors only. Calling it again only changes the level."""
    root = logger()
    if not any(isinstance(h, _TqdmSafeHandler) for h in root.handlers):
        handler = _TqdmSafeHandler()
        handler.setFormatter(_PlainFormatter())
        root.addHandler(handler)
        root.propagate = False  # one line per message even when the program logs to the root too
    root.setLevel(logging.WARNING if quiet else logging.INFO)


class _PlainFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        text = record.getMessage()
        return f"{record.levelname.lower()}: {text}" if record.levelno >= logging.WARNING else text


def showing_progress() -> bool:
    return logger().isEnabledFor(logging.INFO)


def progress(iterable=None, **kwargs) -> tqdm:
    """A tqdm bar on stderr, drawn only while the reloc logger shows info messages."""
    kwargs.setdefault("dynamic_ncols", True)
    return tqdm(iterable, disable=not showing_progress(), **kwargs)
