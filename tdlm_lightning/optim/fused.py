"""A compiled one-pass Langevin step for CPU tensors (``fused_step.c``), built on first use.

The eager step is a dozen torch kernels, each a full pass over the state through memory; on
CPU at the benchmark's size that is a third of an MD step. The C kernel does the same
operations element by element in one pass, rounding as torch does, so it gives the same
numbers bit for bit; `LangevinOptimizer` checks that on this machine before it uses it.

The library is compiled with the system C compiler (``$CC``, else ``cc`` or ``gcc``) for this
CPU (``-march=native``) into a cache directory keyed by the source, the flags, the compiler
and the CPU's feature flags (so a shared home directory on a heterogeneous cluster keeps one
build per kind of node): ``$TDLM_CACHE_DIR``, else ``$XDG_CACHE_HOME/tdlm_lightning``, else
``~/.cache/tdlm_lightning``. No compiler, or a failed build, means the eager step, with one
warning. ``TDLM_FUSED_STEP=0`` turns the kernel off for every optimizer that does not ask for it.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from functools import lru_cache
from pathlib import Path

import torch
from torch import Tensor

__all__ = ["FusedStep", "StepParams", "build_error", "enabled_by_default", "load"]

SOURCE = Path(__file__).with_name("fused_step.c")
FLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fPIC", "-shared")
SCHEMES = {"baoa": 0, "paper": 1}
THERMOSTAT_NONE, THERMOSTAT_DAMP, THERMOSTAT_NOISE = 0, 1, 2
DTYPES = {torch.float32: 0, torch.float64: 1}
MIN_PER_THREAD = 1 << 16
"""Elements per extra thread below which the kernel stays on one thread (a thread start ~20 us)."""


class StepParams(ctypes.Structure):
    """The C struct ``step_params``: what one step does, per param group."""

    _fields_ = [("scheme", ctypes.c_int), ("thermostat", ctypes.c_int), ("walls", ctypes.c_int),
                ("kick", ctypes.c_double), ("drift", ctypes.c_double), ("damping", ctypes.c_double),
                ("low", ctypes.c_double), ("high", ctypes.c_double),
                ("lo_in", ctypes.c_double), ("hi_in", ctypes.c_double)]


class FusedStep:
    """The loaded kernel: one call advances a flat (x, v) pair by a whole Langevin step."""

    def __init__(self, library: ctypes.CDLL, path: Path) -> None:
        self.path = path
        self._step = library.tdlm_langevin_step
        self._step.restype = None
        self._step.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                               ctypes.c_long, ctypes.POINTER(StepParams), ctypes.c_int]

    @staticmethod
    def accepts(tensors: list[Tensor]) -> bool:
        """Whether the kernel can update these (x, v, grad[, noise]): contiguous CPU float32/64 alike."""
        first = tensors[0]
        return (first.device.type == "cpu" and first.dtype in DTYPES
                and all(t.dtype == first.dtype and t.device == first.device and t.is_contiguous()
                        and t.numel() == first.numel() for t in tensors))

    def __call__(self, x: Tensor, v: Tensor, grad: Tensor, noise: Tensor | None, params: StepParams) -> None:
        """x, v <- one step from grad (dE/dx) and noise (already scaled by its std), in place."""
        n = x.numel()
        threads = max(1, min(torch.get_num_threads(), n // MIN_PER_THREAD))
        self._step(DTYPES[x.dtype], x.data_ptr(), v.data_ptr(), grad.data_ptr(),
                   None if noise is None else noise.data_ptr(), n, ctypes.byref(params), threads)


def enabled_by_default() -> bool:
    """False when ``TDLM_FUSED_STEP=0`` (or ``false``/``off``/``no``) is set."""
    return os.environ.get("TDLM_FUSED_STEP", "1").strip().lower() not in ("0", "false", "off", "no")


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


def _build(compiler: str) -> Path:
    """Compile the kernel (once per source, flags, compiler and CPU) and return the library's path."""
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=60).stdout
    key = hashlib.sha256("\0".join([SOURCE.read_text(), *FLAGS, version, _cpu_flags()]).encode()).hexdigest()[:16]
    cache = _cache_dir()
    library = cache / f"fused_step-{key}.so"
    if library.exists():
        return library
    cache.mkdir(parents=True, exist_ok=True)
    fd, partial = tempfile.mkstemp(dir=cache, prefix=library.name, suffix=".partial")
    os.close(fd)
    try:
        done = subprocess.run([compiler, *FLAGS, "-o", partial, str(SOURCE), "-lm", "-lpthread"],
                              capture_output=True, text=True, timeout=300)
        if done.returncode != 0:
            raise RuntimeError(f"{compiler} failed on {SOURCE}:\n{done.stderr.strip()}")
        os.replace(partial, library)  # atomic: concurrent runs of a sweep never load half a file
    finally:
        if os.path.exists(partial):
            os.unlink(partial)
    return library


_BUILD_ERROR: list[str] = []


@lru_cache(maxsize=1)
def load() -> FusedStep | None:
    """The kernel, compiled if need be; None (with one warning) when it cannot be built or loaded."""
    compiler = _compiler()
    try:
        if compiler is None:
            raise RuntimeError("no C compiler found (set CC, or install cc/gcc)")
        path = _build(compiler)
        return FusedStep(ctypes.CDLL(str(path)), path)
    except (OSError, RuntimeError, subprocess.SubprocessError) as error:
        _BUILD_ERROR.append(str(error))
        warnings.warn(f"fused Langevin step unavailable, using the eager step (same numbers, slower): {error}",
                      RuntimeWarning, stacklevel=3)
        return None


def build_error() -> str | None:
    """Why `load` returned None, if it did."""
    return _BUILD_ERROR[-1] if _BUILD_ERROR else None
