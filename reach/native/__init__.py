"""reach's native kernels: C++ compiled for this machine at first use, loaded with ctypes.

`library()` gives the loaded library, or None when it cannot be had here; `unavailable()` says
why (no C++ compiler, `REACH_NATIVE=0`, a failed build, ...). Callers fall back to their torch
code, which computes the same bounds up to the order of additions.

The build: `$CXX` (else `c++`, `g++` or `clang++` on PATH) with `FLAGS`, into a cache folder
(`$REACH_NATIVE_CACHE`, else `$XDG_CACHE_HOME/reach-native`, else `~/.cache/reach-native`),
keyed by a hash of the source, the flags, the compiler's version and the CPU's feature flags
(a library built for one CPU is never loaded on another). The folder is created private (0700)
and refused if another user owns it or others may write to it; a library is written under a
temporary name and renamed into place, so a concurrent or interrupted build never leaves a
partial file where a loader looks. Nothing is built before the first call that asks for it.

Floating point: the flags are the compiler's IEEE defaults plus optimisation. Never
`-ffast-math` or any of its parts (`-fassociative-math`, `-freciprocal-math`,
`-ffinite-math-only`, `-fno-signed-zeros`, `-funsafe-math-optimizations`): the kernels' error
model (reach/rounding.py) allows any order of the additions *within* a dot product, fused
multiply-adds and flushed subnormals, but not rewritten formulas or lost infinities.
`-ffp-contract=fast` (fused multiply-adds) is allowed and stated.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import stat
import subprocess
import tempfile
import threading
import warnings
import weakref
from collections import OrderedDict
from pathlib import Path

__all__ = ["library", "library_for", "unavailable", "PerNetwork", "FLAGS", "SOURCES", "cache_dir"]

SOURCES = (Path(__file__).with_name("interval.cpp"), Path(__file__).with_name("deeppoly.cpp"))
HEADERS = (Path(__file__).with_name("parallel.h"), Path(__file__).with_name("vec.h"))  # included by the sources: part of the cache key
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-pthread", "-ffp-contract=fast", "-fno-fast-math")
_ARCH_FLAGS = ("-march=native",)  # dropped, with a second try, where the compiler rejects it
_VERSION = 2  # reach_native_version() of the library this code expects

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_why: str | None = None
_tried = False
_warned: set[str] = set()  # the callers library_for has warned for


def cache_dir() -> Path:
    env = os.environ.get("REACH_NATIVE_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "reach-native"


def _compiler() -> str | None:
    return os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _private_dir(path: Path) -> str | None:
    """Create `path` (0700) if needed; None if it is safe to load libraries from, else why not."""
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = path.stat()
    except OSError as e:
        return f"cannot create the cache folder {path} ({e})"
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return f"the cache folder {path} belongs to another user"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"others may write to the cache folder {path} (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def _build(cxx: str, version: str) -> tuple[Path | None, str | None]:
    folder = cache_dir()
    bad = _private_dir(folder)
    if bad is not None:
        return None, bad
    sources = b"".join(p.read_bytes() for p in (*SOURCES, *HEADERS))
    errors = []
    for arch in (_ARCH_FLAGS, ()):
        flags = (*FLAGS, *arch)
        key = hashlib.sha256(b"\0".join([sources, " ".join(flags).encode(), version.encode(),
                                         _cpu_flags().encode(), platform.machine().encode()])).hexdigest()[:20]
        target = folder / f"reach_native_{key}.so"
        if target.exists():
            return target, None
        fd, tmp = tempfile.mkstemp(prefix=".build-", suffix=".so", dir=folder)
        os.close(fd)
        try:
            proc = subprocess.run([cxx, *flags, *map(str, SOURCES), "-o", tmp], capture_output=True, text=True,
                                  timeout=300)
            if proc.returncode == 0:
                os.replace(tmp, target)
                return target, None
            errors.append(f"{cxx} {' '.join(flags)}: exit {proc.returncode}: {proc.stderr.strip()[-400:]}")
        except (OSError, subprocess.SubprocessError) as e:
            errors.append(f"{cxx}: {e}")
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    return None, "; ".join(errors)


def _load() -> tuple[ctypes.CDLL | None, str | None]:
    if os.environ.get("REACH_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        return None, "switched off by REACH_NATIVE"
    cxx = _compiler()
    if cxx is None:
        return None, "no C++ compiler (set CXX, or install g++ or clang++)"
    try:
        version = subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError) as e:
        return None, f"the C++ compiler {cxx!r} does not run ({e})"
    path, why = _build(cxx, version)
    if path is None:
        return None, f"the build failed: {why}"
    try:
        lib = ctypes.CDLL(str(path))
        got = lib.reach_native_version()
    except (OSError, AttributeError) as e:
        return None, f"cannot load {path} ({e})"
    if got != _VERSION:
        return None, f"{path} is interface version {got}, this reach expects {_VERSION}"
    _declare(lib)
    return lib, None


def _declare(lib: ctypes.CDLL) -> None:
    P = ctypes.c_void_p
    for name in ("reach_interval_f32", "reach_interval_f64"):
        fn = getattr(lib, name)
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_int64, ctypes.c_int32, P, P, P, P, P, P, P, P, P, P, P, P, ctypes.c_int32,
                       ctypes.c_int32]
    for name in ("reach_deeppoly_f32", "reach_deeppoly_f64"):
        fn = getattr(lib, name)
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_int64, ctypes.c_int32, P, P, P, P, P, P, P, P, P, P, P, P, P, ctypes.c_int32,
                       ctypes.c_int32]
    for name in ("reach_deeppoly_layout_f32", "reach_deeppoly_layout_f64"):
        fn = getattr(lib, name)
        fn.restype = P
        fn.argtypes = [ctypes.c_int32, P, P, P]
    for name in ("reach_deeppoly_layout_free_f32", "reach_deeppoly_layout_free_f64"):
        fn = getattr(lib, name)
        fn.restype = None
        fn.argtypes = [P]


def library() -> ctypes.CDLL | None:
    """The native library (built and loaded on the first call), or None: see `unavailable()`."""
    global _lib, _why, _tried
    if _tried:
        return _lib
    with _lock:
        if not _tried:
            _lib, _why = _load()
            _tried = True
    return _lib


def unavailable() -> str | None:
    """None if `library()` gives the library, else why it cannot (this builds it if not tried)."""
    library()
    return _why


def library_for(what: str, stacklevel: int = 3) -> ctypes.CDLL | None:
    """`library()` for a caller that falls back to its torch code without it: the first time it
    is missing for `what` (e.g. "Interval(native=True)"), one RuntimeWarning says why."""
    lib = library()
    if lib is None and what not in _warned:
        _warned.add(what)
        warnings.warn(f"reach: {what}: {_why}; running the torch code", RuntimeWarning, stacklevel=stacklevel + 1)
    return lib


class PerNetwork:
    """The kernels' per-network arguments (ctypes arrays of widths, flags, weight pointers,
    coefficients), built once per parameter list (`Network.params`, cached per dtype and device)
    and kept for the `size` lists used last. An entry holds its list, so the tensors its pointers
    name stay alive while it is cached, and an id is never reused for another list meanwhile."""

    def __init__(self, size: int = 32):
        self._entries: OrderedDict = OrderedDict()
        self.size = size

    def get(self, params: list, sound: bool, build):
        key = (id(params), sound)
        hit = self._entries.get(key)
        if hit is not None and hit[0] is params:
            self._entries.move_to_end(key)
            return hit[1]
        arrays = build()
        self._entries[key] = (params, arrays)
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)
        return arrays


class Owned:
    """An object the library made (a network's weights laid out for a kernel: `reach_*_layout_*`),
    freed with `free` once nothing refers to this."""

    def __init__(self, ptr: int | None, free):
        if not ptr:
            raise MemoryError("reach: the native library could not allocate a weights layout")
        self.ptr = ptr
        self._free = weakref.finalize(self, free, ptr)
