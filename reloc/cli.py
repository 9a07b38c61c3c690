"""What every reloc command line shares: option types with one wording, and the one ``main`` wrapper.

    p.add_argument("--fps", type=positive_float)           # "argument --fps: must be > 0, got '0'"
    sys.exit(run_main(main))                               # in ``if __name__ == "__main__":``

``run_main`` turns an expected failure (a ``reloc.errors.RelocError``: bad data, checkpoint, source or
option; an ``OSError``: a missing file, an output that cannot be written, a full disk) into one
``error: ...`` line and exit code 2; anything else (a bug, e.g. a numpy ValueError) into one line naming
the log file that holds the traceback; Ctrl-C into a quiet exit 130. This module imports only the
standard library and reloc.errors (reloc.log when a command starts): it is loaded before torch so that
Ctrl-C during start-up is quiet too (see ``quiet_interrupts_until_main``).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path

from reloc.errors import RelocError

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130
ERROR_LOG = "reloc-error.log"
# Where a command's output goes, first found first: the traceback of a crash is logged beside it.
OUTPUT_OPTIONS = ("--out", "--json", "--summary", "--trajectory", "--plot", "--rrd")


# ----------------------------------------------------------------------------- option types
def _number(kind: type, text: str) -> int | float:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                         f"got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def _bounded(kind: type, text: str, ok: Callable[[float], bool], rule: str) -> int | float:
    value = _number(kind, text)
    if not ok(value):
        raise argparse.ArgumentTypeError(f"must be {rule}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    return _bounded(int, text, lambda v: v > 0, "> 0")


def non_negative_int(text: str) -> int:
    return _bounded(int, text, lambda v: v >= 0, ">= 0")


def positive_float(text: str) -> float:
    return _bounded(float, text, lambda v: v > 0, "> 0")


def non_negative_float(text: str) -> float:
    return _bounded(float, text, lambda v: v >= 0, ">= 0")


def unit_interval(text: str) -> float:
    return _bounded(float, text, lambda v: 0 <= v <= 1, "between 0 and 1")


def int_range(low: int, high: int) -> Callable[[str], int]:
    def in_range(text: str) -> int:
        return _bounded(int, text, lambda v: low <= v <= high, f"between {low} and {high}")

    in_range.__name__ = f"int_{low}_{high}"  # argparse names the type in its messages
    return in_range


def add_quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="warnings and errors only: no progress bars or messages")


def parse(p: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """``p.parse_args(argv)``, then messages and progress bars as ``--quiet`` says (``reloc.log``)."""
    args = p.parse_args(argv)
    from reloc.log import configure

    configure(quiet=getattr(args, "quiet", False))
    return args


# ----------------------------------------------------------------------------- the main wrapper
def describe(error: BaseException) -> str:
    """One line for an expected error; OSErrors as 'what: path' instead of '[Errno 13] ...'."""
    if isinstance(error, OSError) and error.strerror:
        return f"{error.strerror}: {error.filename}" if error.filename not in (None, "") else error.strerror
    return str(error) or type(error).__name__


def notes(error: BaseException) -> str:
    """What the code that saw the error added to it (``add_note``), e.g. which output was kept."""
    return "".join(f"; {note}" for note in getattr(error, "__notes__", ()))


def _option_value(argv: Sequence[str], names: Sequence[str]) -> str | None:
    for i, arg in enumerate(argv):
        for name in names:
            if arg == name and i + 1 < len(argv):
                return argv[i + 1]
            if arg.startswith(name + "="):
                return arg[len(name) + 1:]
    return None


def write_error_log(text: str, output: str | None) -> Path:
    """Beside the output (in it when it is a folder), or a temporary file when that cannot be written."""
    if output:
        out = Path(output)
        folder = out if out.is_dir() else out.parent
        try:
            log = folder / ERROR_LOG
            log.write_text(text)
            return log
        except OSError:
            pass
    fd, name = tempfile.mkstemp(prefix="reloc-error-", suffix=".log")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return Path(name)


def run_main(main: Callable[[list[str] | None], int], argv: list[str] | None = None) -> int:
    """Call ``main(argv)`` and turn whatever escapes it into one line on stderr and an exit code."""
    if threading.current_thread() is threading.main_thread():  # signal handlers can only be set there
        signal.signal(signal.SIGINT, signal.default_int_handler)  # from here on Ctrl-C is a KeyboardInterrupt
    try:
        from reloc.log import configure  # inside the try: Ctrl-C while it imports is an interrupt too

        configure()  # a command shows its messages and progress bars unless it is given --quiet
        return main(argv)
    except SystemExit as e:  # argparse: its usage and one error line are already printed
        return e.code if isinstance(e.code, int) else (0 if e.code is None else EXIT_ERROR)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (RelocError, OSError) as e:
        print(f"error: {describe(e)}{notes(e)}", file=sys.stderr)
        return EXIT_ERROR
    except Exception as e:  # noqa: BLE001  (a bug: the traceback goes to a file, the console gets one line)
        args = sys.argv[1:] if argv is None else argv
        log = write_error_log(traceback.format_exc(), _option_value(args, OUTPUT_OPTIONS))
        print(f"error: unexpected {type(e).__name__}: {e}{notes(e)} (full traceback in {log})", file=sys.stderr)
        return 1


# ----------------------------------------------------------------------------- SIGTERM with worker processes
def end_on_sigterm() -> None:
    """SIGTERM (``kill``, ``timeout``, a cluster's or a container's stop) ends the command as Ctrl-C does,
    its worker processes with it. Ctrl-C in a terminal reaches a labelling's SfM processes through their
    process group; a SIGTERM to this process alone did not: they ran on as orphans, and its half-written
    output stayed behind. Call it in ``__main__``."""
    signal.signal(signal.SIGTERM, _interrupt_workers_then_self)


WORKERS_GRACE_S = 5.0  # a worker inside a long COLMAP call sees no Ctrl-C until it returns: then killed


def _interrupt_workers_then_self(signum, frame) -> None:
    import multiprocessing  # the workers this process started (not multiprocessing's resource tracker)

    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends at once
    workers = [c.pid for c in multiprocessing.active_children() if c.pid is not None]
    tree = [p for w in workers for p in (w, *descendants(w))]
    _signal_all(tree, signal.SIGINT)  # what Ctrl-C sends them: each ends as it would then
    deadline = time.monotonic() + WORKERS_GRACE_S
    while time.monotonic() < deadline and any(map(_running, tree)):
        time.sleep(0.05)
    _signal_all([p for p in tree if _running(p)], signal.SIGKILL)  # their work is in a temporary folder
    raise KeyboardInterrupt


def _signal_all(pids: list[int], signum: int) -> None:
    for pid in pids:
        try:
            os.kill(pid, signum)
        except ProcessLookupError:
            pass


def _state_and_parent(stat: Path) -> tuple[str, int] | None:
    """A process's state letter and parent pid from its /proc/PID/stat, "pid (name) state ppid ..." (the
    name may hold spaces and parentheses); None when it is gone."""
    try:
        fields = stat.read_text().rsplit(")", 1)[1].split()
        return fields[0], int(fields[1])
    except (OSError, ValueError, IndexError):
        return None


def _running(pid: int) -> bool:
    found = _state_and_parent(Path(f"/proc/{pid}/stat"))
    return found is not None and found[0] != "Z"


def descendants(pid: int) -> list[int]:
    """The processes below ``pid``, nearest first (from /proc: none where there is no /proc)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        found = _state_and_parent(stat)
        if found is not None:
            children.setdefault(found[1], []).append(int(stat.parent.name))
    found, todo = [], list(children.get(pid, []))
    while todo:
        found.append(todo.pop(0))
        todo += children.get(found[-1], [])
    return found


# ----------------------------------------------------------------------------- Ctrl-C during start-up
def _exit_quietly(signum, frame) -> None:
    os.write(2, b"interrupted\n")
    os._exit(EXIT_INTERRUPTED)  # nothing has been written yet; no cleanup to run, no traceback to print


def quiet_interrupts_until_main() -> None:
    """Ctrl-C while ``python -m reloc.X`` is still importing (torch takes a second or more) exits quietly
    with 130; ``run_main`` restores the normal KeyboardInterrupt once the command itself starts."""
    signal.signal(signal.SIGINT, _exit_quietly)
