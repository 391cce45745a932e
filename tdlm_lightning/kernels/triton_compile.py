"""Compile every Triton kernel variant the package launches for real GPU targets, with no GPU.

Triton's interpreter (``TRITON_INTERPRET=1``, how the tests run the kernels on CPU) executes the
Python of a kernel and so accepts code that the compiler rejects; this module runs the real
compiler instead: ``triton.compile`` of each variant for a `GPUTarget` (sm_80, sm_90 by
default), down to PTX and, with the ``ptxas`` that Triton ships, to a cubin, whose resource use
``ptxas -v`` reports. A variant is one kernel with one set of constexprs (scheme, noise mode,
walls, damping, dtype, tile width), as each kernel module's ``compile_variants()`` lists them.

    python -m tdlm_lightning.kernels.triton_compile [--arch 80 90] [--only SUBSTRING] [--json FILE]
        [--record]

prints registers, spill bytes, shared memory and compile time per variant and architecture, and
exits non-zero on a compile error or a spill. A full compile takes minutes on two cores, so the
reports are kept in `RECORD` under a content key (`variant_key`: the kernel's source with every
Triton function it calls, its constexprs, signature, options, the architecture and Triton's
version), as a compiler cache keeps objects: ``--record`` writes it, and `reports` compiles
only the variants whose key it lacks, so a changed kernel is always compiled again.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

__all__ = ["ARCHS", "RECORD", "Report", "compile_variant", "reports", "variant_key", "variants"]

ARCHS = (80, 90)
"""Ampere (A100) and Hopper (H100, H200)."""
KERNEL_MODULES = ("triton_step", "triton_forces", "triton_first_layer")
RECORD = Path(__file__).with_name("triton_compile_record.json")
"""The reports of the last full compile, by `variant_key`."""
PTXAS_LINE = re.compile(r"(\d+) bytes spill stores, (\d+) bytes spill loads.*?Used (\d+) registers", re.S)


@dataclass(frozen=True)
class Report:
    """One variant compiled for one architecture (``error`` set where it did not compile)."""

    name: str
    arch: int
    registers: int = 0
    spill_bytes: int = 0
    shared_bytes: int = 0
    seconds: float = 0.0
    num_warps: int = 4
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None and self.spill_bytes == 0


def variants(only: str | None = None) -> list[tuple]:
    """(name, kernel, signature, constexprs, options) of every launchable variant, from each
    kernel module's ``compile_variants()`` (a module that is not there is skipped)."""
    found = []
    for name in KERNEL_MODULES:
        try:
            module = importlib.import_module(f"tdlm_lightning.kernels.{name}")
        except ModuleNotFoundError as error:
            if error.name != f"tdlm_lightning.kernels.{name}":
                raise
            continue
        found.extend(module.compile_variants())
    return [v for v in found if only is None or only in v[0]]


def _pointer_alignment(signature: dict) -> dict:
    """The launch's usual specialisation: every pointer argument 16-byte aligned (a torch allocation is)."""
    return {(i,): [["tt.divisibility", 16]] for i, kind in enumerate(signature.values()) if kind.startswith("*")}


def _resources(ptx: str, arch: int) -> tuple[int, int]:
    """Registers and spill bytes (stores + loads) from ``ptxas -v`` of the PTX."""
    from triton.backends.nvidia.compiler import get_ptxas

    suffix = "a" if arch >= 90 else ""
    with tempfile.TemporaryDirectory() as folder:
        source = Path(folder) / "kernel.ptx"
        source.write_text(ptx)
        done = subprocess.run([get_ptxas(arch).path, "-v", f"--gpu-name=sm_{arch}{suffix}", str(source), "-o",
                               str(Path(folder) / "kernel.cubin")], capture_output=True, text=True, check=True)
    match = PTXAS_LINE.search(done.stdout + done.stderr)
    if match is None:
        raise RuntimeError(f"ptxas -v printed no resource line: {done.stderr[-500:]}")
    stores, loads, registers = (int(g) for g in match.groups())
    return registers, stores + loads


def compile_variant(variant: tuple, arch: int) -> Report:
    """Compile one variant for sm_<arch>; a failure is a `Report` with its error."""
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    name, kernel, signature, constexprs, options = variant
    signature = {**signature, **{key: "constexpr" for key in constexprs}}
    warps = options.get("num_warps", 4)
    start = time.perf_counter()
    try:
        source = ASTSource(kernel, signature, constexprs, attrs=_pointer_alignment(signature))
        compiled = triton.compile(source, target=GPUTarget("cuda", arch, 32), options=options)
        registers, spills = _resources(compiled.asm["ptx"], arch)
    except Exception as error:  # noqa: BLE001 - every failure is reported with its variant
        return Report(name, arch, seconds=time.perf_counter() - start, num_warps=warps,
                      error=f"{type(error).__name__}: {str(error).strip()[:2000]}")
    return Report(name, arch, registers, spills, compiled.metadata.shared, time.perf_counter() - start, warps)


def variant_key(variant: tuple, arch: int) -> str:
    """What a variant's compiled code depends on, hashed: a report under this key is this code's."""
    import triton

    name, kernel, signature, constexprs, options = variant
    text = repr((kernel.cache_key, sorted((k, repr(v)) for k, v in constexprs.items()), sorted(signature.items()),
                 sorted(options.items()), arch, triton.__version__))
    return hashlib.sha256(text.encode()).hexdigest()


def reports(archs: Iterable[int] = ARCHS, only: str | None = None, record: Path = RECORD) -> list[Report]:
    """Every variant's report for every architecture: from ``record`` where it holds this code's
    key, else compiled now."""
    known = json.loads(record.read_text()) if record.exists() else {}
    found = []
    for variant in variants(only):
        for arch in archs:
            saved = known.get(variant_key(variant, arch))
            found.append(Report(**saved) if saved is not None else compile_variant(variant, arch))
    return found


def main(argv: list[str] | None = None) -> int:
    """Print the report table; 1 if any variant failed to compile or spills."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--arch", type=int, nargs="+", default=list(ARCHS), help="compute capabilities, e.g. 80 90")
    parser.add_argument("--only", help="compile the variants whose name contains this")
    parser.add_argument("--json", type=Path, help="also write the reports here, after every row")
    parser.add_argument("--record", action="store_true", help=f"keep the reports in {RECORD.name} (see the module)")
    args = parser.parse_args(argv)
    done, record = [], {}
    print(f"{'variant':76s} {'sm':>3s} {'warps':>5s} {'regs':>5s} {'spill B':>8s} {'shared B':>8s} {'s':>6s}")
    for variant in variants(args.only):
        for arch in args.arch:
            report = compile_variant(variant, arch)
            done.append(report)
            record[variant_key(variant, arch)] = asdict(report)
            if report.error is not None:
                print(f"{report.name:76s} {report.arch:3d}  FAILED: {report.error.splitlines()[0][:200]}")
            else:
                print(f"{report.name:76s} {report.arch:3d} {report.num_warps:5d} {report.registers:5d} "
                      f"{report.spill_bytes:8d} {report.shared_bytes:8d} {report.seconds:6.1f}", flush=True)
            if args.json is not None:  # after every row, so an interrupted run keeps what it measured
                args.json.write_text(json.dumps([asdict(r) for r in done], indent=1))
    if args.record:
        RECORD.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    bad = [r for r in done if not r.ok]
    print(f"{len(done)} compiled, {len(bad)} failed or spilled")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
