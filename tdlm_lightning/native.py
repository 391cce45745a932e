"""Small C kernels shipped as source, compiled on first use with the system C compiler.

Used where a loop over the state in one pass beats a chain of torch kernels (each a full pass
through memory) and can round exactly as they do, so the numbers stay those of the eager path;
the two exceptions, the first layer's marked-pixel gathers (`marked_pixels`) and the layers above
it (`upper_layers`), say so. Kernels that run on several threads split their work so that the
result does not depend on how many (`kernel_threads`).
A library is compiled with ``$CC`` (else ``cc`` or ``gcc``) for this CPU (``-march=native``)
into a cache directory, keyed by the source and the local headers it includes, the flags, the
compiler and the CPU's feature flags (so a shared home directory on a heterogeneous cluster
keeps one build per kind of node): ``$TDLM_CACHE_DIR``, else ``$XDG_CACHE_HOME/tdlm_lightning``,
else ``~/.cache/tdlm_lightning``. The file appears atomically, so parallel jobs may race for it. No
compiler, or a failed build, gives None and one warning; callers then run the eager path.
``TDLM_NATIVE=0`` turns every compiled kernel off where the caller does not insist on it.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import re
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple, TypeVar

import torch

__all__ = ["FLAGS", "Library", "enabled", "kernel_threads", "lend_threads", "load", "load_checked", "problem"]

PACKAGE = Path(__file__).resolve().parent
FLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-Wno-psabi", "-fPIC", "-shared")
"""No contraction of a*b+c beyond the kernels' explicit fma(): they round as torch's kernels do."""


def enabled() -> bool:
    """False when ``TDLM_NATIVE=0`` (or ``false``/``off``/``no``) is set: eager torch kernels everywhere."""
    return os.environ.get("TDLM_NATIVE", "1").strip().lower() not in ("0", "false", "off", "no")


_lent_threads = 0


def kernel_threads() -> int:
    """Threads a compiled kernel may run on: torch's intra-op count, plus those `lend_threads` lends."""
    return torch.get_num_threads() + _lent_threads


@contextmanager
def lend_threads(count: int) -> Iterator[None]:
    """Inside the block compiled kernels may use ``count`` threads more than torch's intra-op count:
    for a caller that lowered torch's count to leave a core to a helper thread. Torch's OpenMP
    kernels then wait at their barriers for a descheduled thread; these kernels join their
    threads once per call, and their results are the same on any number of threads."""
    global _lent_threads
    _lent_threads += count
    try:
        yield
    finally:
        _lent_threads -= count


def _cache_dir() -> Path:
    if os.environ.get("TDLM_CACHE_DIR"):
        return Path(os.environ["TDLM_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "tdlm_lightning"


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return os.uname().machine


LOCAL_INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"', re.MULTILINE)


def _source_texts(source: Path) -> list[str]:
    """The text of ``source`` and of the local headers it includes (``#include "..."``), recursively:
    what the build depends on besides flags and compiler."""
    texts, seen, pending = [], set(), [source]
    while pending:
        path = pending.pop(0).resolve()
        if path in seen:
            continue
        seen.add(path)
        text = path.read_text()
        texts.append(text)
        pending.extend(path.parent / name for name in LOCAL_INCLUDE.findall(text))
    return texts


def _build(source: Path, compiler: str) -> Path:
    """Compile ``source`` (once per source and headers, flags, compiler and CPU) and return the library's path."""
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=60).stdout
    key = hashlib.sha256("\0".join([*_source_texts(source), *FLAGS, version, _cpu_flags()]).encode()).hexdigest()[:16]
    cache = _cache_dir()
    library = cache / f"{source.stem}-{key}.so"
    if library.exists():
        return library
    cache.mkdir(parents=True, exist_ok=True)
    fd, partial = tempfile.mkstemp(dir=cache, prefix=library.name, suffix=".partial")
    os.close(fd)
    try:
        done = subprocess.run([compiler, *FLAGS, "-o", partial, str(source), "-lm", "-lpthread"],
                              capture_output=True, text=True, timeout=300)
        if done.returncode != 0:
            raise RuntimeError(f"{compiler} failed on {source}:\n{done.stderr.strip()}")
        os.replace(partial, library)  # atomic: concurrent jobs never load half a file
    finally:
        if os.path.exists(partial):
            os.unlink(partial)
    return library


class Library(NamedTuple):
    """A loaded kernel library and the file it came from."""

    handle: ctypes.CDLL
    path: Path


_PROBLEMS: dict[str, str] = {}
Kernel = TypeVar("Kernel")


@lru_cache(maxsize=None)
def load(source: str) -> Library | None:
    """The library built from ``source`` (a path relative to the package); None, with one warning,
    when it cannot be built or loaded (`problem` says why)."""
    path = PACKAGE / source
    compiler = _compiler()
    try:
        if compiler is None:
            raise RuntimeError("no C compiler found (set CC, or install cc/gcc)")
        library = _build(path, compiler)
        return Library(ctypes.CDLL(str(library)), library)
    except (OSError, RuntimeError, subprocess.SubprocessError) as error:
        _PROBLEMS[source] = str(error)
        warnings.warn(f"compiled kernel {source} unavailable, using the torch path instead (slower): {error}",
                      RuntimeWarning, stacklevel=3)
        return None


def load_checked(source: str, wrap: Callable[[Library], Kernel],
                 mismatch: Callable[[Kernel], str | None]) -> Kernel | None:
    """The kernel ``wrap`` makes of ``source``'s library, if it builds and ``mismatch`` (a probe run
    against the eager torch path) finds no difference; else None, with one warning."""
    library = load(source)
    if library is None:
        return None
    kernel = wrap(library)
    difference = mismatch(kernel)
    if difference is not None:
        _PROBLEMS[source] = f"{library.path} differs from the eager path ({difference})"
        warnings.warn(f"compiled kernel {source} not used: {_PROBLEMS[source]}; the eager path runs instead",
                      RuntimeWarning, stacklevel=3)
        return None
    return kernel


def problem(source: str) -> str | None:
    """Why `load` or `load_checked` gave None for ``source``, if it did."""
    return _PROBLEMS.get(source)
