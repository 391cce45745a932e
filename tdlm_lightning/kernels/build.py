"""Build and load the compiled CPU kernels: one torch extension of the sources in ``csrc/``.

Each source registers its ops in the ``tdlm`` namespace of ``torch.library`` (``torch.ops.tdlm``)
and runs on torch's own thread pool. torch's ``cpp_extension`` builds them with the system C++
compiler for this CPU (``-march=native`` on x86, ``-mcpu=native`` on ARM) and keeps the build in
its extensions directory (``$TORCH_EXTENSIONS_DIR``, by default under ``~/.cache``), so only the
first run waits for it. The extension's name carries the CPU's architecture and a digest of its
feature flags, so nodes of different kinds that share a home directory keep a build each.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
from functools import lru_cache
from pathlib import Path
from types import ModuleType

import torch

__all__ = ["FLAGS", "SOURCES", "KernelBuildError", "cpu_description", "cpu_flags", "load"]

SOURCES = sorted((Path(__file__).resolve().parent / "csrc").glob("*.cpp"))
FLAGS = ["-O3", "-ffp-contract=off", "-fno-math-errno", "-fopenmp-simd"]
"""No contraction of a*b+c beyond the kernels' explicit fma (they round as written, on every CPU);
``#pragma omp simd`` marks the loops to vectorise (no OpenMP runtime)."""


class KernelBuildError(RuntimeError):
    """The compiled kernels could not be built or loaded here (no compiler, a failed build)."""


def cpu_flags() -> str:
    """The CPU's feature flags, as the kernel reads them (/proc/cpuinfo; the platform elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.split(":")[0].strip() in ("flags", "Features"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def cpu_description() -> str:
    """The CPU model and the widest vector instruction set torch found on it, e.g. 'AMD EPYC (AVX2)'."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.split(":")[0].strip() in ("model name", "Model", "CPU part"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model} ({torch.backends.cpu.get_cpu_capability()})"


def _openmp_flags() -> list[str]:
    """OpenMP for `at::parallel_for` (without it the ops run on one thread), sharing torch's runtime
    (its bundled libgomp has the soname the extension links to). Apple's compiler has no
    -fopenmp: there the kernels run on one thread."""
    return [] if platform.system() == "Darwin" else ["-fopenmp"]


def _arch_flags() -> list[str]:
    machine = platform.machine().lower()
    if machine in ("x86_64", "amd64", "i686"):
        return ["-march=native"]
    if machine in ("aarch64", "arm64"):
        return ["-mcpu=native"]
    return []


def _sources_digest() -> str:
    digest = hashlib.sha256()
    for path in SOURCES + sorted(SOURCES[0].parent.glob("*.h")) if SOURCES else []:
        digest.update(path.read_bytes())
    return digest.hexdigest()[:10]


def _put_ninja_on_path() -> None:
    """torch's cpp_extension runs `ninja` from PATH; the `ninja` package installs it beside the
    interpreter, which is not on PATH when the venv is not activated."""
    if shutil.which("ninja") is None:
        try:
            import ninja
        except ImportError:
            return
        os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")


def _not_about_cuda_home(record: logging.LogRecord) -> bool:
    return not record.getMessage().startswith("No CUDA runtime is found")


def _import_cpp_extension() -> ModuleType:
    """torch's cpp_extension, imported without the warning it logs at import where a CUDA toolkit is
    installed but no GPU runs ("No CUDA runtime is found, using CUDA_HOME=..."): these kernels are
    CPU code and never use it."""
    logger = logging.getLogger("torch.utils.cpp_extension")
    logger.addFilter(_not_about_cuda_home)
    try:
        from torch.utils import cpp_extension
    finally:
        logger.removeFilter(_not_about_cuda_home)
    return cpp_extension


@lru_cache(maxsize=1)
def load() -> None:
    """Build (first time only) and load the kernels, registering ``torch.ops.tdlm``; raises
    `KernelBuildError` with the compiler's message when that fails."""
    cpp_extension = _import_cpp_extension()
    _put_ninja_on_path()
    cpu = hashlib.sha256(cpu_flags().encode()).hexdigest()[:8]
    name = f"tdlm_kernels_{platform.machine().lower()}_{cpu}_{_sources_digest()}"
    try:
        cpp_extension.load(name=name, sources=[str(s) for s in SOURCES],
                           extra_cflags=FLAGS + _arch_flags() + _openmp_flags(), extra_ldflags=_openmp_flags(),
                           is_python_module=False, verbose=False)
    except (RuntimeError, OSError, ImportError) as error:
        raise KernelBuildError(f"the native kernels did not build or load: {str(error).strip()[-2000:]}") from error
