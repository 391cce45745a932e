"""A model of one MD step on a GPU, kernel by kernel: bytes, FLOPs and the slower of the two limits.

    python benchmarks/step_traffic.py [--M 2000 --N 10 --L 10 --replicas 160] [--launch-us 5 ...]

Two GPU paths:

* the eager path (``machine.backend=torch``: `TorchForces` and `LangevinOptimizer(capturable=True)`,
  foreach update and branch-free fold), run once on CPU under the dispatch mode of `aten_traffic`,
  which records every aten op's bytes read and written and the FLOPs of the matrix products
  (2 m n k; an elementwise op counts one operation per output element), with the walls folded in
  the GPU's passes, so the kernel count is the GPU's;
* the fused path (``machine.backend=triton``), counted from the shapes, per MD step:
  K1 the first-layer fields J_1 S_0^T (a GEMM), K2 ``layer_norms_`` (pass 1), K3 E and 1/E
  (four tiny ops), K4 ``layer_forces_step_`` (pass 2 with the Langevin update of S and its
  Philox noise fused in), K5 the first-layer weight gradient d_1 S_0 (a GEMM), K6 the blocks'
  dE/dJ summed (three small ops), K7 ``langevin_step_`` over the packed J's, K8 the device-side
  Philox counter advanced.

The first layer's two GEMMs (2 R N M N0 FLOPs each) run in one of three ways: fp32 on the CUDA
cores, TF32 tensor cores, or the exact split: J_1 (and d_1) as three bf16 pieces, three bf16
products with fp32 accumulation, exact because S_0 is +/-1 (the images are then read as bf16).

Assumptions: caches are ignored and each tensor is read or written once per kernel (the state,
121 MB at 160 replicas, is over twice an H100's 50 MB of L2); a kernel takes the slowest of its
bytes at the attainable bandwidth, its instruction issue (fp32 and int32 instructions share the
SMs' issue slots, the fp32 peak's rate; int32 runs at half of it), its tensor-core FLOPs, and a
floor per launch; a step is the sum of its kernels or the host's launch time, whichever is
longer (launches are asynchronous). The fused passes compute on [NP, 128] tiles (NP = the width
padded to a power of two >= 16) and every lane computes, masked or not: the hidden-layer dots
are FMAs on padded NP x NP tiles (``tl.dot`` in IEEE fp32) and the elementwise work counts the
padded lanes. Instruction counts are as the kernels are written, before the compiler merges
any (an upper estimate); the special-function unit (exp, reciprocal) is not a limit here.
Memory instructions and the scheduling of the GEMMs' tiles are not modeled.
"""

from __future__ import annotations

import argparse
import math
from collections import Counter
from dataclasses import dataclass, replace

import aten_traffic
import bench

PAPER_STEPS = 50_000_000
FIG3 = dict(M=2000, N=10, L=10, replicas=160)
PIXELS = 784
CLASSES = 2
BLOCK_IMAGES = 64
"""Images per program of the fused passes (`kernels.triton_forces.TILES`, float32 at tile side 16)."""
E_OPS = 4
"""E = sqrt(sum of the blocks' r^2) and 1/E (0 where E = 0): sum, sqrt, reciprocal, nan_to_num."""
DJ_OPS = 3
"""The blocks' dE/dJ summed, then copied into the gradients of J_mid and J_out."""
FIRST_LAYER = ("fp32", "tf32", "split")
DEVICES = (1, 2, 4)
FLOAT32 = 4


@dataclass(frozen=True)
class Gpu:
    """What limits a kernel on one GPU: bandwidth in bytes/s, peaks in FLOP/s (an FMA is two)."""

    name: str
    spec_bandwidth: float
    attainable: float
    fp32: float
    tf32: float
    bf16: float

    @property
    def bandwidth(self) -> float:
        return self.spec_bandwidth * self.attainable

    @property
    def issue(self) -> float:
        """Instructions per second at the fp32 peak (one per lane and clock)."""
        return self.fp32 / 2


ATTAINABLE = 3.0 / 3.35
"""Share of the spec bandwidth a streaming copy attains on HBM3 (~3.0 of 3.35 TB/s): an assumption."""
H100 = Gpu("H100 SXM", 3.35e12, ATTAINABLE, 67e12, 495e12, 990e12)
"""NVIDIA H100 Tensor Core GPU datasheet (SXM5): 3.35 TB/s HBM3; FP32 67 TFLOP/s; TF32 and BF16
tensor cores 989 and 1979 TFLOP/s with sparsity, half of it dense; 50 MB L2. The H100
architecture whitepaper: 128 FP32 and 64 INT32 lanes per SM."""
H200 = replace(H100, name="H200 SXM", spec_bandwidth=4.8e12)
"""NVIDIA H200 Tensor Core GPU datasheet (SXM): 4.8 TB/s HBM3e, the H100's compute."""
PRECISION = {"": "fp32", "tf32": "tf32", "bf16": "3 x bf16"}


def gpu_named(device_name: str) -> Gpu | None:
    """The modeled GPU that ``torch.cuda.get_device_name()`` names (an H100 with HBM3 is the SXM
    part, the PCIe and NVL ones have other memory), or None."""
    if "H200" in device_name:
        return H200
    return H100 if "H100" in device_name and "HBM3" in device_name else None


@dataclass(frozen=True)
class Host:
    """The host's cost of a step's launches, and the device's least time per kernel, in seconds."""

    launch: float = 5e-6
    """One launch through a torch op from Python (~4-6 us for torch.library ops)."""
    graph_replay: float = 10e-6
    """One replay of a captured CUDA graph."""
    graph_steps: int = 100
    """MD steps per graph (`trainer.cuda_graph_steps` of trainer=gpu)."""
    kernel_floor: float = 2e-6
    """Device time of a kernel with next to no work."""

    def time(self, launches: int, graphed: bool) -> float:
        return self.graph_replay / self.graph_steps if graphed else launches * self.launch


# Instructions per padded element, as the kernels are written (triton_forces, triton_step).
TANH = 8            # 2h, exp (a scale and ex2), + 1, a division (reciprocal, product, fix-up), 1 - q
NORM = TANH + 2     # the residual and its squared sum
FORCE = TANH + 6    # g = r / E, d = g (th^2 - 1), dE/dS = g + J^T d
DRIFT = 26          # x += h v and the branch-free fold at the walls (clamps, round-half-even, flip)
UPDATE = {"baoa": 2 * DRIFT + 3, "paper": DRIFT + 3}  # + kick, thermostat, noise scale
UPDATE_INT = {"baoa": 2, "paper": 1}                  # the fold's copysign
PHILOX_INT = 10 * (2 + 2 + 4 + 2) / 4  # per value: 10 rounds of 2 mul-hi, 2 mul, 4 xor, 2 add per 4 values
BOX_MULLER = 40 / 2                    # per value: ~40 fp32 instructions per pair
ADDRESS_INT = 2                        # per element and tile load or store: an address FMA and a mask compare
SPLIT = 5                              # per element split into three bf16 pieces


@dataclass(frozen=True)
class Kernel:
    """One kernel's work (launches > 1: that many tiny ops counted together)."""

    key: str
    name: str
    read: float
    written: float
    fma: float = 0.0
    fp32_ops: float = 0.0
    int_ops: float = 0.0
    tensor_flops: float = 0.0
    tensor: str = ""
    launches: int = 1

    @property
    def bytes(self) -> float:
        return self.read + self.written

    @property
    def flops(self) -> float:
        """FLOPs as counted for a TFLOP/s figure: 2 per FMA, 1 per other fp32 operation, tensor FLOPs."""
        return 2 * self.fma + self.fp32_ops + self.tensor_flops

    def limits(self, gpu: Gpu, host: Host) -> dict[str, float]:
        """Seconds by each limit: bytes, issue slots, int32 lanes, tensor cores, launches."""
        peak = {"tf32": gpu.tf32, "bf16": gpu.bf16}.get(self.tensor, gpu.fp32)
        return {"bytes": self.bytes / gpu.bandwidth,
                "issue": (self.fma + self.fp32_ops + self.int_ops) / gpu.issue,
                "int32": self.int_ops / (gpu.issue / 2),
                "tensor": self.tensor_flops / peak,
                "launch": self.launches * host.kernel_floor}

    def time(self, gpu: Gpu, host: Host) -> tuple[float, str]:
        """The kernel's modeled seconds and the limit that sets them."""
        limits = self.limits(gpu, host)
        bound = max(limits, key=limits.get)
        return limits[bound], bound


def padded_width(width: int) -> int:
    return max(16, 1 << (width - 1).bit_length())


def _gemm(key: str, name: str, read: float, written: float, product: float, split_elements: float,
          first_layer: str) -> Kernel:
    """A first-layer GEMM of ``product`` multiply-adds in fp32, TF32 or three bf16 pieces."""
    if first_layer == "fp32":
        return Kernel(key, name, read, written, fma=product)
    if first_layer == "tf32":
        return Kernel(key, name, read, written, tensor_flops=2 * product, tensor="tf32")
    return Kernel(key, name, read, written, fp32_ops=SPLIT * split_elements, tensor_flops=3 * 2 * product,
                  tensor="bf16")


def fused_kernels(replicas: int, N: int, M: int, L: int, first_layer: str = "split", scheme: str = "baoa",
                  gemm_pixels: int = PIXELS, classes: int = CLASSES, block_images: int = BLOCK_IMAGES) -> list[Kernel]:
    """The fused path's kernels of one MD step (float32 state), counted from the shapes; the first
    layer's GEMMs run over ``gemm_pixels`` of the 784 pixels (all, or the ones not constant)."""
    if first_layer not in FIRST_LAYER:
        raise ValueError(f"first_layer must be one of {FIRST_LAYER}, got {first_layer!r}")
    R, e, hidden = replicas, FLOAT32, L - 1
    NP, blocks = padded_width(max(N, classes)), math.ceil(M / block_images)
    tile = R * NP * blocks * block_images  # lanes of one layer's tiles over all replicas
    S, layer, J_in, product = hidden * R * N * M, R * N * M, R * N * PIXELS, R * N * M * gemm_pixels
    J_up = (L - 2) * R * N * N + R * classes * N
    image_bytes = 2 if first_layer == "split" else e  # +/-1 is exact in bf16
    images, labels, inverse = M * gemm_pixels * image_bytes, classes * M * e, R * L * e
    partial, partial_J = R * L * blocks * e, R * blocks * hidden * NP * NP * e
    noise = PHILOX_INT + BOX_MULLER
    J = J_in + J_up
    return [
        _gemm("K1", "fields J_1 S_0^T", J_in * e + images, layer * e, product, J_in, first_layer),
        Kernel("K2", "layer_norms_", (layer + S) * e + J_up * e + labels, partial,
               fma=hidden * tile * NP, fp32_ops=L * tile * NORM, int_ops=L * tile * ADDRESS_INT),
        Kernel("K3", "E, 1/E", partial + 2 * inverse, 2 * inverse, fp32_ops=partial / e, launches=E_OPS),
        Kernel("K4", "layer_forces_step_", (layer + 2 * S + J_up) * e + labels + inverse,
               (2 * S + layer) * e + partial_J,
               fma=3 * hidden * tile * NP,
               fp32_ops=L * tile * FORCE + hidden * tile * (UPDATE[scheme] + BOX_MULLER),
               int_ops=hidden * tile * (UPDATE_INT[scheme] + PHILOX_INT + 4 * ADDRESS_INT) + L * tile * ADDRESS_INT),
        _gemm("K5", "grad J_1 = d_1 S_0", layer * e + images, J_in * e, product, layer, first_layer),
        Kernel("K6", "grad J_mid, J_out", partial_J + J_up * e, J_up * e, fp32_ops=partial_J / e, launches=DJ_OPS),
        Kernel("K7", "langevin_step_ (J)", 3 * J * e, 2 * J * e, fp32_ops=J * (UPDATE[scheme] + BOX_MULLER),
               int_ops=J * (UPDATE_INT[scheme] + PHILOX_INT + 5 * ADDRESS_INT)),
        Kernel("K8", "Philox counter + 1", 8, 8),
    ]


def eager_kernels(machine: bench.Simulation) -> list[Kernel]:
    """The eager GPU path's kernels of one MD step, as `aten_traffic` counts them."""
    return [Kernel("eager", op.name, op.read, op.written, fma=op.fma, fp32_ops=op.ops)
            for op in aten_traffic.step_ops(machine)]


def state_bytes(replicas: int, N: int, M: int, L: int, classes: int = CLASSES) -> int:
    return FLOAT32 * replicas * ((L - 1) * N * M + N * PIXELS + (L - 2) * N * N + classes * N)


def gpu_time(kernels: list[Kernel], gpu: Gpu, host: Host) -> float:
    return sum(k.time(gpu, host)[0] for k in kernels)


def step_time(kernels: list[Kernel], gpu: Gpu, host: Host, graphed: bool) -> float:
    """Seconds per MD step: the device's kernels or the host's launches, whichever is longer."""
    return max(gpu_time(kernels, gpu, host), host.time(sum(k.launches for k in kernels), graphed))


def binding(kernels: list[Kernel], gpu: Gpu, host: Host) -> tuple[Kernel, float, str]:
    """The kernel that takes the most time, its seconds and its limit."""
    times = [(k, *k.time(gpu, host)) for k in kernels]
    return max(times, key=lambda t: t[1])


def _table(kernels: list[Kernel], gpu: Gpu, host: Host, state: float) -> None:
    print(f"  {'kernel':31s} {'MB':>7s} {'x state':>7s} {'GFLOP':>7s} {'Gop int':>7s} {'us bytes':>8s} "
          f"{'us comp':>8s} {'us':>7s}  bound")
    for k in kernels:
        limits = k.limits(gpu, host)
        t, bound = k.time(gpu, host)
        compute = max(limits["issue"], limits["int32"], limits["tensor"])
        label = f"{k.key} {k.name}" + (f" [{PRECISION[k.tensor]}]" if k.key in ("K1", "K5") else "")
        print(f"  {label:31s} {k.bytes / 1e6:7.1f} {k.bytes / state:7.2f} {k.flops / 1e9:7.2f} {k.int_ops / 1e9:7.2f} "
              f"{limits['bytes'] * 1e6:8.1f} {compute * 1e6:8.1f} {t * 1e6:7.1f}  {bound}")


FLAGS = (("--h100-bandwidth", H100.spec_bandwidth, "H100 bytes/s (spec)"),
         ("--h200-bandwidth", H200.spec_bandwidth, "H200 bytes/s (spec)"),
         ("--attainable", ATTAINABLE, "share of the spec bandwidth attained"),
         ("--fp32-tflops", H100.fp32 / 1e12, "CUDA cores"), ("--tf32-tflops", H100.tf32 / 1e12, "dense"),
         ("--bf16-tflops", H100.bf16 / 1e12, "dense"), ("--launch-us", Host.launch * 1e6, "host time a launch"),
         ("--graph-replay-us", Host.graph_replay * 1e6, "host time a graph replay"),
         ("--kernel-floor-us", Host.kernel_floor * 1e6, "least device time a kernel"),
         ("--steps", PAPER_STEPS, "MD steps of the projected run"))


def _parse(argv: list[str] | None) -> tuple[argparse.Namespace, tuple[Gpu, ...], Host]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for key, default in (*FIG3.items(), ("gemm-pixels", PIXELS), ("block-images", BLOCK_IMAGES),
                         ("graph-steps", Host.graph_steps)):
        parser.add_argument(f"--{key}", type=int, default=default)
    parser.add_argument("--scheme", choices=sorted(UPDATE), default="baoa")
    for flag, default, text in FLAGS:
        parser.add_argument(flag, type=float, default=default, help=text)
    args = parser.parse_args(argv)
    if args.L < 3 or min(args.M, args.N, args.replicas, args.graph_steps, args.block_images) < 1:
        parser.error("--L must be >= 3, and --M, --N, --replicas, --graph-steps, --block-images >= 1")
    if not 1 <= args.gemm_pixels <= PIXELS:
        parser.error(f"--gemm-pixels must be in 1..{PIXELS}, got {args.gemm_pixels}")
    if args.replicas % max(DEVICES):
        parser.error(f"--replicas must be divisible by {max(DEVICES)} (split evenly over {DEVICES} GPUs)")
    compute = dict(attainable=args.attainable, fp32=args.fp32_tflops * 1e12, tf32=args.tf32_tflops * 1e12,
                   bf16=args.bf16_tflops * 1e12)
    gpus = (replace(H100, spec_bandwidth=args.h100_bandwidth, **compute),
            replace(H200, spec_bandwidth=args.h200_bandwidth, **compute))
    host = Host(args.launch_us * 1e-6, args.graph_replay_us * 1e-6, args.graph_steps, args.kernel_floor_us * 1e-6)
    return args, gpus, host


def _print_fused(fused: dict, R: int, gpu: Gpu, host: Host, state: float) -> None:
    print(f"\nfused path (machine.backend=triton), {R} replicas on one {gpu.name} (model):")
    split = fused[R, "split"]
    others = [[fused[R, p][i] for p in ("fp32", "tf32")] for i in (0, 4)]
    _table(split[:1] + others[0] + split[1:5] + others[1] + split[5:], gpu, host, state)
    for p in FIRST_LAYER:
        moved = sum(k.bytes for k in fused[R, p])
        print(f"  step, first layer {p}: {gpu_time(fused[R, p], gpu, host) * 1e6:.1f} us on the GPU; its bytes "
              f"alone {moved / gpu.bandwidth * 1e6:.1f} us ({moved / state:.2f} x the state)")


def _lane_slots(N: int, L: int, scheme: str) -> str:
    """K4's issue slots per padded lane of a hidden layer, by what issues them."""
    upper = L / (L - 1)  # the output layer's share of the per-layer work
    slots = {"dots": 3 * padded_width(max(N, CLASSES)), "forces": FORCE * upper, "update": UPDATE[scheme],
             "Box-Muller": BOX_MULLER, "Philox": PHILOX_INT,
             "other int": UPDATE_INT[scheme] + 4 * ADDRESS_INT + ADDRESS_INT * upper}
    return ", ".join(f"{name} {n:.1f}" for name, n in slots.items()) + f"; {sum(slots.values()):.0f} in all"


def _print_targets(hours: dict, fused: dict, R: int, gpus: tuple[Gpu, ...], host: Host, steps: float) -> None:
    for gpu, d, limit in ((gpus[0], 1, 3.0), (gpus[1], 1, 2.0), (gpus[0], 2, 2.0)):
        got = hours[gpu.name, d, "fused split"][1]
        kernel, seconds, bound = binding(fused[R // d, "split"], gpu, host)
        verdict = "reached" if got <= limit else (
            f"not reached: the step needs {limit * 3600 / steps * 1e6:.0f} us, {kernel.key} {kernel.name} alone "
            f"takes {seconds * 1e6:.0f} us ({bound}-bound) of the step's {got * 3600 / steps * 1e6:.0f} us "
            f"({got / limit:.2f}x the target)")
        print(f"target <= {limit:.0f} h on {d} x {gpu.name} (fused, split first layer, graphed): {got:.2f} h, "
              + verdict)


def main(argv: list[str] | None = None) -> dict:
    """Print the model; returns its numbers: the kernels, per-GPU step times and the Fig. 3 hours."""
    args, gpus, host = _parse(argv)
    shape = dict(N=args.N, M=args.M, L=args.L)
    R, state = args.replicas, state_bytes(args.replicas, **shape)
    print(f"M={args.M} N={args.N} L={args.L} replicas={R} float32, scheme {args.scheme}: state {state / 1e6:.1f} MB; "
          f"{int(args.steps):,} steps")
    for gpu in gpus:
        print(f"{gpu.name}: {gpu.spec_bandwidth / 1e12:.2f} TB/s spec, {gpu.bandwidth / 1e12:.2f} attainable; fp32 "
              f"{gpu.fp32 / 1e12:.0f}, TF32 {gpu.tf32 / 1e12:.0f}, bf16 {gpu.bf16 / 1e12:.0f} TFLOP/s (dense)")
    print(f"host: {host.launch * 1e6:.1f} us a launch; graphs of {host.graph_steps} steps at "
          f"{host.graph_replay * 1e6:.1f} us a replay; {host.kernel_floor * 1e6:.1f} us least per kernel")
    per_device = {R // d for d in DEVICES}
    options = dict(scheme=args.scheme, gemm_pixels=args.gemm_pixels, block_images=args.block_images)
    fused = {(r, p): fused_kernels(r, **shape, first_layer=p, **options) for r in per_device for p in FIRST_LAYER}
    eager = {r: eager_kernels(aten_traffic.eager_machine(r, **shape)) for r in per_device}
    for gpu in gpus:
        _print_fused(fused, R, gpu, host, state)
    print(f"  K4's issue slots per padded lane of a hidden layer: {_lane_slots(args.N, args.L, args.scheme)}")
    launches = {"eager": sum(k.launches for k in eager[R]), "fused": sum(k.launches for k in fused[R, "split"])}
    small = next((r for r in range(1, R + 1) if gpu_time(fused_kernels(r, **shape, **options), gpus[0], host)
                  >= host.time(launches["fused"], False)), R)
    print(f"  without graphs the host's launches bind the fused step below {small} replicas per {gpus[0].name}")
    by_name = Counter()
    for k in eager[R]:
        by_name[k.name] += k.bytes
    total = sum(by_name.values())
    print(f"\neager path (machine.backend=torch), counted: {len(eager[R])} kernels, {total / 1e6:.0f} MB = "
          f"{total / state:.1f} x the state; most: "
          + ", ".join(f"{name} {n / state:.1f}x" for name, n in by_name.most_common(4)))
    for gpu in gpus:
        print(f"  {gpu.name}: {gpu_time(eager[R], gpu, host) * 1e6:.0f} us on the GPU per step")
    print(f"\nhost per step: eager path {launches['eager']} launches = "
          f"{host.time(launches['eager'], False) * 1e6:.0f} us, fused {launches['fused']} = "
          f"{host.time(launches['fused'], False) * 1e6:.0f} us; from graphs {host.time(0, True) * 1e6:.2f} us "
          f"({host.graph_replay * 1e6:.0f} us / {host.graph_steps} steps)")
    paths = {"eager": lambda r: eager[r]} | {f"fused {p}": lambda r, p=p: fused[r, p] for p in FIRST_LAYER}
    hours = {}
    print(f"\nFig. 3 projection, hours for {int(args.steps):,} steps of {R} replicas (model; launched / graphed):")
    print(f"  {'GPU':10s} {'devices':>7s}" + "".join(f"{name:>18s}" for name in paths))
    for gpu in gpus:
        for d in DEVICES:
            for name, kernels_at in paths.items():
                hours[gpu.name, d, name] = tuple(args.steps * step_time(kernels_at(R // d), gpu, host, graphed) / 3600
                                                 for graphed in (False, True))
            cells = (hours[gpu.name, d, name] for name in paths)
            print(f"  {gpu.name:10s} {d:7d}" + "".join(f"{launched:10.2f} /{graphed:6.2f}"
                                                        for launched, graphed in cells))
    print()
    _print_targets(hours, fused, R, gpus, host, args.steps)
    return {"state_bytes": state, "eager": eager[R], "fused": fused[R, "split"], "launches": launches,
            "hours": hours, "gpus": gpus, "host": host}


if __name__ == "__main__":
    main()
