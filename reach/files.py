"""Writing files atomically: a reader never sees a half-written file, and a crash leaves the old
one in place (write a temporary file in the same folder, fsync, rename over the target). Reading
files a user hands in: `read_maybe_gzipped` (a `.gz` file is read through gzip, as VNN-COMP
publishes its benchmarks), `read_user_text` (a text file, every failure one clear error), `json_loads` (any nesting is bad input, never a crash) and
`find_bool` (a boolean where a number belongs). And `stdout_closed`: what a command-line tool
does when the reader of its output goes away (`... | head`)."""

from __future__ import annotations

import gzip
import io
import json
import os
import sys
import tempfile
import zlib
from pathlib import Path

__all__ = ["atomic_write_bytes", "atomic_write_text", "read_maybe_gzipped", "read_user_text", "json_loads",
           "find_bool", "stdout_closed", "EXIT_STDOUT_CLOSED"]

EXIT_STDOUT_CLOSED = 141  # 128 + SIGPIPE, what a shell reports for a writer whose reader left


def stdout_closed() -> int:
    """After a BrokenPipeError on stdout (the reader left, e.g. `verify ... | head`): point the
    stdout file descriptor at /dev/null, so that the interpreter's last flush cannot fail again,
    and return the exit code to leave with (141), without a traceback: the reader has what it
    wanted, and every file the command writes is written atomically or not at all."""
    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, sys.stdout.fileno())
        os.close(fd)
    except (OSError, ValueError, AttributeError):  # no real descriptor behind sys.stdout (a test's capture)
        pass
    return EXIT_STDOUT_CLOSED


def _mode_for(path: Path) -> int:
    """The permissions a plain open() would give a new file (0o666 less the umask), or those of
    the file being replaced: mkstemp's private 0o600 must not leak into the result."""
    try:
        return path.stat().st_mode & 0o7777
    except FileNotFoundError:
        umask = os.umask(0)  # the only portable way to read it; set back at once
        os.umask(umask)
        return 0o666 & ~umask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = _mode_for(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def read_maybe_gzipped(path: str | os.PathLike) -> bytes:
    """The bytes of `path`, decompressed when its name ends in `.gz`. Every failure is an OSError
    (FileNotFoundError, IsADirectoryError, ...); a damaged or truncated gzip stream is
    `gzip.BadGzipFile` (an OSError) saying so, not the EOFError or zlib.error gzip raises."""
    path = Path(path)
    data = path.read_bytes()
    if path.suffix.lower() != ".gz":
        return data
    try:
        return gzip.decompress(data)
    except (EOFError, zlib.error, gzip.BadGzipFile) as e:
        raise gzip.BadGzipFile(f"not a readable gzip file ({e})") from None


def read_user_text(path: str | os.PathLike, what: str = "file", error: type[Exception] = ValueError,
                   hint: str = "", gzipped: bool = False) -> str:
    """The text (UTF-8, universal newlines) of a file a user named as their `what` ("instances
    file", "box file"), read through gzip when `gzipped` and its name ends in `.gz`. Any failure
    is `error` with a message that names the file and the problem, never a traceback: missing
    ("no such {what}" and `hint`), a directory, not UTF-8 text, or unreadable (the system's
    reason, or gzip's)."""
    path = Path(path)
    try:
        if gzipped:
            return io.TextIOWrapper(io.BytesIO(read_maybe_gzipped(path)), encoding="utf-8").read()
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: no such {what}{hint}") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory, not a {what}") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file (not UTF-8)") from None
    except OSError as e:
        raise error(f"{path}: cannot read ({e.strerror or e})") from None


def json_loads(text: str):
    """`json.loads`, with nesting too deep for Python's parser (a RecursionError) reported as the
    `json.JSONDecodeError` every reader already handles: a hostile file is bad input, not a crash."""
    try:
        return json.loads(text)
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply (more levels of [ or { than the parser allows)",
                                   text if isinstance(text, str) else "", 0) from None


def find_bool(x) -> str | None:
    """The path (e.g. "[2][0]") of the first JSON boolean among nested lists, else None: where a
    number is expected, `true` must not be read as 1. Iterative: any nesting depth."""
    stack = [(x, "")]
    while stack:
        v, where = stack.pop()
        if isinstance(v, bool):
            return where or "(the value)"
        if isinstance(v, (list, tuple)):
            stack.extend((item, f"{where}[{i}]") for i, item in reversed(list(enumerate(v))))
    return None
