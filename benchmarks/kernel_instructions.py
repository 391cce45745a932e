"""Instructions per lane of the fused step's compiled Triton kernels (sm_90 SASS), against the model's counts.

    python benchmarks/kernel_instructions.py [--arch 90] [--replicas 160]

Compiles, with no GPU, the Triton kernels of the Fig. 3 step (float32, tile side 16) for the
target with ``triton.compile`` (the variants `tdlm_lightning.kernels.triton_compile` lists),
disassembles the cubin with the ``nvdisasm`` that Triton ships, and counts the instructions on
the kernel's main path (up to its last EXIT: the slow paths of IEEE division and square root
that follow it are rarely taken). The kernels' loops are unrolled (``tl.static_range``), so the
count over a program's lanes is what each lane issues. Printed per kernel: instructions per
lane (a lane: an element of one layer's [NP, images] tile, or one element of the step), by kind,
next to the model's issue slots per lane (`step_traffic`), and the model's time of the kernel
on an H100 with the compiled count in place of its own.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import tempfile
from collections import Counter

import step_traffic

KERNELS = (("K2", "layer_norms float32 side=16"), ("K4", "layer_forces+step baoa float32 side=16"),
           ("K7", "langevin_step float32 baoa walls=True noise=philox damp=True"))
"""The model's kernels and the variant of each at the Fig. 3 shape (baoa, walls, philox noise)."""
KINDS = (("fp32 FMA", r"^FFMA$"), ("fp32 other", r"^(FADD|FMUL|FSETP|FSEL|FSET|FMNMX|MUFU|FCHK|HFMA2|I2FP|F2I)"),
         ("int", r"^(IMAD|IADD3|LOP3|ISETP|SHF|LEA|SEL|SGXT|VIADD|IMNMX|PLOP3|P2R|R2P)"),
         ("memory", r"^(LDG|STG|LDS|STS|STSM|LDSM|LDC|ULDC)"), ("other", r"."))
INSTRUCTION = re.compile(r"/\*[0-9a-f]{4,5}\*/\s+(?:@!?U?P\w+\s+)?([A-Z][A-Z0-9_]*)")


def main_path(sass: str) -> Counter:
    """Instruction names up to the last EXIT of a disassembly."""
    names = [m.group(1) for m in map(INSTRUCTION.search, sass.splitlines()) if m]
    last = max((i for i, name in enumerate(names) if name == "EXIT"), default=len(names) - 1)
    return Counter(names[: last + 1])


def compiled_counts(variant: tuple, arch: int) -> Counter:
    """The main path's instructions of one variant compiled for sm_<arch>."""
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    name, kernel, signature, constexprs, options = variant
    signature = {**signature, **{key: "constexpr" for key in constexprs}}
    aligned = {(i,): [["tt.divisibility", 16]] for i, kind in enumerate(signature.values()) if kind.startswith("*")}
    compiled = triton.compile(ASTSource(kernel, signature, constexprs, attrs=aligned),
                              target=GPUTarget("cuda", arch, 32), options=options)
    nvdisasm = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "nvdisasm")
    with tempfile.NamedTemporaryFile(suffix=".cubin") as cubin:
        cubin.write(compiled.asm["cubin"])
        cubin.flush()
        sass = subprocess.run([nvdisasm, "-c", cubin.name], capture_output=True, text=True, check=True).stdout
    return main_path(sass)


def lanes_per_thread(constexprs: dict, options: dict) -> int:
    threads = 32 * options.get("num_warps", 4)
    lanes = constexprs["NP"] * constexprs["BM"] if "NP" in constexprs else 64 * constexprs["GROUPS"]
    return lanes // threads


def by_kind(counts: Counter) -> dict[str, int]:
    kinds = Counter()
    for name, n in counts.items():
        kinds[next(kind for kind, pattern in KINDS if re.search(pattern, name))] += n
    return {kind: kinds[kind] for kind, _ in KINDS}


def main(argv: list[str] | None = None) -> dict[str, float]:
    """Print the table; returns the compiled instructions per lane of each kernel."""
    from tdlm_lightning.kernels import triton_compile

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--arch", type=int, default=90)
    parser.add_argument("--replicas", type=int, default=step_traffic.FIG3["replicas"])
    args = parser.parse_args(argv)
    shape = {key: step_traffic.FIG3[key] for key in ("N", "M", "L")}
    model = {k.key: k for k in step_traffic.fused_kernels(args.replicas, **shape)}
    NP = step_traffic.padded_width(shape["N"])
    tile = args.replicas * NP * -(-shape["M"] // step_traffic.BLOCK_IMAGES) * step_traffic.BLOCK_IMAGES
    elements = {"K2": tile, "K4": tile, "K7": model["K7"].bytes / 5 / step_traffic.FLOAT32}
    variants = {v[0]: v for v in triton_compile.variants()}
    gpu, host, result = step_traffic.H100, step_traffic.Host(), {}
    print(f"sm_{args.arch}, Fig. 3 step ({args.replicas} replicas); per lane: compiled (by kind) | model; "
          f"the kernel's model time on an {gpu.name}")
    for key, prefix in KERNELS:
        found = [v for name, v in variants.items() if name.startswith(prefix)]
        if not found:
            print(f"  {key}: no variant named {prefix!r} to compile")
            continue
        variant = found[0]
        counts = compiled_counts(variant, args.arch)
        per_lane = sum(counts.values()) / lanes_per_thread(variant[3], variant[4])
        kernel = model[key]
        modeled = (kernel.fma + kernel.fp32_ops + kernel.int_ops) / elements[key]
        compiled = step_traffic.Kernel(key, kernel.name, kernel.read, kernel.written, fp32_ops=per_lane * elements[key])
        kinds = by_kind(counts)
        share = ", ".join(f"{kind} {n / lanes_per_thread(variant[3], variant[4]):.0f}" for kind, n in kinds.items())
        print(f"  {key} {variant[0]}: {per_lane:.0f} ({share}) | model {modeled:.0f}; "
              f"{compiled.time(gpu, host)[0] * 1e6:.0f} us ({compiled.time(gpu, host)[1]}) against the model's "
              f"{kernel.time(gpu, host)[0] * 1e6:.0f} us ({kernel.time(gpu, host)[1]})")
        result[key] = per_lane
    return result


if __name__ == "__main__":
    main()
