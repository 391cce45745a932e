"""The CPU reference of the GPU check: one Langevin step in every mode and the philox fill, by the native ops.

    python benchmarks/make_gpu_reference.py [--out benchmarks/gpu_reference.pt]

Runs the compiled CPU kernels (``torch.ops.tdlm.langevin_step_`` and ``philox_normal_``, through
the wrappers of `tdlm_lightning.md.fused`) on probe inputs and saves inputs and results, so that
a GPU machine checks its Triton kernels against the CPU's numbers without building the C++
(``tests/test_gpu_reference.py``, which also checks on a CPU that the file still is what the
native kernels give). The step runs for each scheme (baoa, paper), box (walls at +/-1, an
off-centre box, no walls), noise (none, damping only, a noise buffer, the philox stream at
counters past 2^31 and 2^32) and dtype (float32, float64), on positions inside, on and just
inside each wall, beyond them by less and by many box widths, NaN, +/-inf, subnormal and signed
zero values in x, v and the gradient; the fill at counters from 0 to past 2^40, with first
values that are not whole groups of 64.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import torch

from tdlm_lightning.md import fused
from tdlm_lightning.md.hyper import parse

DEFAULT = Path(__file__).resolve().parent / "gpu_reference.pt"
PROBE = 256
DTYPES = {"float32": torch.float32, "float64": torch.float64}
BOXES = ((-1.0, 1.0), (-0.3, 0.9), None)
MODES = ("none", "damp", "buffer", "philox")
STREAMS = ((0x1234, 0xFEDCBA98, 2**31 + 5, 70), (0xDEADBEEF, 42, 2**32 + 5, 2**33 + 3))
"""(key0, key1, counter, first) of the philox steps: the first for every mode, the second too at +/-1."""
FILLS = ((1100, 0, 0, (1, 2)), (1100, 5, 2**31 - 1, (7, 9)), (1100, 131, 2**31, (0x1234, 0xFEDCBA98)),
         (1100, 70, 2**32 + 5, (0x1234, 0xFEDCBA98)), (777, 2**40 + 12_345, 2**33 + 1, (0xDEADBEEF, 42)),
         (1100, 63, 2**40 + 3, (0xFFFFFFFF, 0xFFFFFFFF)))
"""(n, first, counter, key) of the fills."""
DT, MASS = 0.1, 1.3


def probe(dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """x, v, grad: random rows at speeds from 1e-2 to 1e4 after a table of the edge cases."""
    tiny = torch.finfo(dtype).tiny / 4  # subnormal
    inf, nan = math.inf, math.nan
    edges = [  # (x, v, grad)
        (0.0, 0.0, 0.0), (-0.0, -0.0, -0.0), (1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.9, 0.0, 0.0), (-0.3, 0.0, 0.0),
        (0.9, 2.0, 0.0), (-1.0, -3.0, 1.0), (1.0 + 1e-7, 0.0, 0.0), (1.5, 0.0, 0.0), (-2.5, 1.0, 0.0),
        (7.25, -4.0, 2.0), (0.5, 1e30, 0.0), (0.5, -1e30, 1.0), (-0.2, 50.0, -3.0), (0.1, 0.3, 1e30),
        (nan, 0.1, 0.0), (0.1, nan, 0.0), (0.1, 0.1, nan), (inf, 0.0, 0.0), (-inf, 0.0, 0.0), (0.1, inf, 0.0),
        (0.1, -inf, 0.0), (0.1, 0.0, inf), (0.1, 0.0, -inf), (tiny, tiny, tiny), (-tiny, 0.0, tiny),
        (0.0, -tiny, -tiny),
    ]
    g = torch.Generator().manual_seed(11)
    n = PROBE - len(edges)
    x = torch.rand(n, generator=g, dtype=torch.float64) * 2.4 - 1.2
    v = torch.randn(n, generator=g, dtype=torch.float64) * 10.0 ** (torch.arange(n) % 7 - 2).double()
    grad = torch.randn(n, generator=g, dtype=torch.float64)
    table = torch.tensor(edges, dtype=torch.float64).T
    x, v, grad = (torch.cat([t, r]).to(dtype) for t, r in zip(table, (x, v, grad)))
    x[len(edges):len(edges) + 2] = torch.nextafter(torch.tensor([1.0, -1.0], dtype=dtype), torch.zeros(2, dtype=dtype))
    return {"x": x, "v": v, "grad": grad}


def step_cases() -> list[dict[str, Any]]:
    """Every step mode: its dtype, the wrapper's keyword arguments and the noise buffer (mode buffer)."""
    cases = []
    for dtype in DTYPES:
        for scheme in ("baoa", "paper"):
            for bounds in BOXES:
                streams = STREAMS if bounds == (-1.0, 1.0) else STREAMS[:1]
                for mode, stream in [(m, STREAMS[0]) for m in MODES[:3]] + [("philox", s) for s in streams]:
                    temperature = 0.7 if mode in ("buffer", "philox") else 0.0
                    friction = 0.0 if mode == "none" else 0.8
                    hyper = parse(dict(dt=DT, temperature=temperature, friction=friction, mass=MASS, bounds=bounds,
                                       scheme=scheme))
                    noise = None
                    if mode == "buffer":
                        g = torch.Generator().manual_seed(len(cases))
                        noise = torch.randn(PROBE, generator=g, dtype=DTYPES[dtype]) * hyper.noise_std
                    cases.append({"dtype": dtype, "mode": mode, "noise": noise, "kwargs": dict(
                        scheme=scheme, kick=hyper.kick, drift=hyper.drift, damping=hyper.damping,
                        noise_std=hyper.noise_std, bounds=bounds, philox=stream if mode == "philox" else None)})
    return cases


def run_step(case: dict[str, Any], x: torch.Tensor, v: torch.Tensor, grad: torch.Tensor) -> None:
    """One step of ``case`` on x, v in place, by the kernels of their device."""
    noise = None if case["noise"] is None else case["noise"].to(x.device)
    fused.langevin_step_(x, v, grad, noise=noise, **case["kwargs"])


def run_fill(fill: dict[str, Any], device: str) -> torch.Tensor:
    """The fill of ``fill`` on ``device``, times std 0.7."""
    out = torch.empty(fill["n"], dtype=DTYPES[fill["dtype"]], device=device)
    return fused.philox_normal_(out, fill["first"], fill["counter"], fill["key"], 0.7)


def reference() -> dict[str, Any]:
    """The probes, each step case with its x, v after the step, and each fill with its values."""
    if fused.implementation("cpu") != "native":
        raise SystemExit("the reference comes from the native CPU kernels: unset TRITON_INTERPRET")
    problem = fused.problem("cpu")
    if problem is not None:
        raise SystemExit(f"the native CPU kernels do not build here: {problem}")
    probes = {name: probe(dtype) for name, dtype in DTYPES.items()}
    steps = []
    for case in step_cases():
        x, v, grad = (probes[case["dtype"]][k].clone() for k in ("x", "v", "grad"))
        run_step(case, x, v, grad)
        steps.append({**case, "x": x, "v": v})
    fills = []
    for dtype in DTYPES:
        for n, first, counter, key in FILLS:
            fill = {"dtype": dtype, "n": n, "first": first, "counter": counter, "key": key}
            fills.append({**fill, "out": run_fill(fill, "cpu")})
    return {"probes": probes, "steps": steps, "fills": fills}


def load(path: Path = DEFAULT) -> dict[str, Any]:
    """The saved reference (plain values and tensors only)."""
    return torch.load(path, weights_only=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT)
    args = parser.parse_args(argv)
    data = reference()
    torch.save(data, args.out)
    print(f"{args.out}: {len(data['steps'])} steps, {len(data['fills'])} fills, {args.out.stat().st_size / 1e3:.0f} kB")


if __name__ == "__main__":
    main()
