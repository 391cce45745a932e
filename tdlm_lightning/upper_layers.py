"""The energies and forces of layers 2..L, replica by replica, in one compiled pass per layer.

In `hamiltonian.analytic_forces` the layers above the first are batched products and
elementwise kernels, about fifteen passes over arrays the size of the state, and every layer's
tanh is kept until the down-terms are formed (a state's worth of temporaries). `upper_layers.c`
(built by `tdlm_lightning.native`) takes one replica at a time and each of its layers in two
passes over that layer's block, which stays in cache; it keeps no more than a few layers of
scratch per thread. The same library takes layer 1 from its fields on (`UpperLayers.first_layer`:
tanh, residual, energy, g and d in two compiled passes, in place of six torch kernels and the
norm's reduction: 0.35 against 0.5-0.6 ms a step at the issue's config).

Its roundings are its own (documented in the C file: fma chains in index order, the sum of
squares in double lanes, tanh from `tanh_poly.h`), fixed by the source, so a seed's trajectory is
the same on every run and thread count, but not the same bits as the eager path, whose products
are MKL's. Before first use a probe checks it against autograd in float64, to 1e-12.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable
from functools import lru_cache

import torch
from torch import Tensor

from tdlm_lightning import native

SOURCE = "upper_layers.c"
DTYPES = {torch.float32: 0, torch.float64: 1}
MAX_WIDTH = 64
"""Widest hidden layer the kernel takes (above it the products are real GEMMs, better left to BLAS)."""
ALIGNMENT = 64
MIN_PER_THREAD = 1 << 18
"""Hidden-spin numbers per extra thread below which a call stays on one thread: a thread's start
and join (~50 us here) cost more than it saves below that (the default run's 36k stays on one, and
so does layer 1 at the issue's config, 160k: 0.57 ms on two threads against 0.27 ms on one, timed
alone)."""


class UpperProblem(ctypes.Structure):
    """The C struct ``upper_problem``."""

    _fields_ = [(name, ctypes.c_void_p) for name in ("S", "J_mid", "J_out", "labels", "grad_S", "grad_J_mid",
                                                     "grad_J_out", "norms")] \
        + [(name, ctypes.c_long) for name in ("n_hidden", "R", "M", "N", "NL")] + [("need_forces", ctypes.c_int)] \
        + [("fields", ctypes.c_void_p), ("field_row", ctypes.c_long)]


class UpperLayers:
    """The loaded kernel: energies E_2..E_L and, if asked, their forces, for all replicas."""

    def __init__(self, library: native.Library) -> None:
        self.path = library.path
        self._run = library.handle.tdlm_upper_layers
        self._run.restype = None
        self._run.argtypes = [ctypes.c_int, ctypes.POINTER(UpperProblem), ctypes.c_void_p, ctypes.c_int]
        self._first = library.handle.tdlm_first_layer
        self._first.restype = None
        self._first.argtypes = [ctypes.c_int, ctypes.POINTER(UpperProblem), ctypes.c_int]
        self._scratch = library.handle.tdlm_upper_scratch
        self._scratch.restype = ctypes.c_long
        self._scratch.argtypes = [ctypes.c_int, ctypes.c_long, ctypes.c_long, ctypes.c_long]
        self._tanh = library.handle.tdlm_tanh_poly
        self._tanh.restype = None
        self._tanh.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long]
        self.vectorised = bool(library.handle.tdlm_upper_vectorised())
        """Built with AVX-512, where it beats the torch kernels (without: correct, not used for speed)."""

    def tanh(self, x: Tensor) -> Tensor:
        """tanh(x) as the kernel computes it (`tanh_poly.h`), for contiguous CPU float32/64 x."""
        out = torch.empty_like(x)
        self._tanh(DTYPES[x.dtype], x.data_ptr(), out.data_ptr(), x.numel())
        return out

    def scratch_bytes(self, dtype: torch.dtype, M: int, N: int, n_labels: int) -> int:
        """Bytes of scratch each thread of a call needs."""
        return self._scratch(DTYPES[dtype], M, N, n_labels)

    @staticmethod
    def accepts(S: Tensor, labels: Tensor) -> bool:
        """Whether the kernel takes this problem (CPU float32/64, hidden width <= MAX_WIDTH, L >= 2)."""
        return (S.device.type == "cpu" and S.dtype in DTYPES and labels.dtype == S.dtype
                and S.shape[-1] <= MAX_WIDTH and S.shape[0] >= 1)

    @staticmethod
    def _threads(work: int, R: int) -> int:
        """Threads for a call: `native.kernel_threads()`, at most one per replica and per
        MIN_PER_THREAD numbers of work."""
        return max(1, min(native.kernel_threads(), R, work // MIN_PER_THREAD))

    def first_layer(self, S: Tensor, fields: Tensor, grad_S: Tensor, norms: Tensor, need_forces: bool) -> None:
        """Layer 1 from its fields h = S_0 J_1^T ([M, R*N], rows with unit stride): norms[0] = E_1 and,
        with need_forces, grad_S[0] = g_1 = (S_1 - tanh h) / E_1 and h <- d_1 = (tanh(h)^2 - 1) g_1
        (laid out as h), which the first layer's weight gradient reads."""
        n_hidden, R, M, N = S.shape
        if fields.shape != (M, R * N) or fields.stride(1) != 1 or fields.dtype != S.dtype:
            raise ValueError(f"layer 1's fields must be [{M}, {R * N}] {S.dtype} with unit column stride, "
                             f"got {tuple(fields.shape)} {fields.dtype} with strides {fields.stride()}")
        problem = UpperProblem(S=S.data_ptr(), grad_S=grad_S.data_ptr(), norms=norms.data_ptr(), n_hidden=n_hidden,
                               R=R, M=M, N=N, need_forces=int(need_forces), fields=fields.data_ptr(),
                               field_row=fields.stride(0))
        self._first(DTYPES[S.dtype], ctypes.byref(problem), self._threads(S[0].numel(), R))

    def __call__(self, state: tuple[Tensor, ...], labels: Tensor, grads: tuple[Tensor, ...], norms: Tensor,
                 scratch: Tensor, need_forces: bool) -> None:
        """norms[1:] = E_2..E_L; with need_forces, dE/dS_2.., dE/dJ_2.. written and the down-terms of
        layer 2 added to grads.S[0] (which holds layer 1's own term). All tensors contiguous; the
        threads are `native.kernel_threads()`, at most one per replica, per `scratch_bytes` of scratch
        and per MIN_PER_THREAD hidden spins."""
        S, _, J_mid, J_out = state
        n_hidden, R, M, N = S.shape
        per_thread = self.scratch_bytes(S.dtype, M, N, labels.shape[1])
        room = scratch.numel() * scratch.element_size() // per_thread
        if room < 1 or scratch.data_ptr() % ALIGNMENT:
            raise ValueError(f"the upper-layer scratch ({scratch.numel() * scratch.element_size()} bytes at "
                             f"{scratch.data_ptr():#x}) needs {per_thread} bytes, 64-byte aligned")
        threads = min(self._threads(S.numel(), R), room)
        problem = UpperProblem(S.data_ptr(), J_mid.data_ptr(), J_out.data_ptr(), labels.data_ptr(),
                               grads[0].data_ptr(), grads[2].data_ptr(), grads[3].data_ptr(), norms.data_ptr(),
                               n_hidden, R, M, N, labels.shape[1], int(need_forces))
        self._run(DTYPES[S.dtype], ctypes.byref(problem), scratch.data_ptr(), threads)


def reference_upper_layers(state: tuple[Tensor, ...], labels: Tensor) -> tuple[Tensor, tuple[Tensor, ...]]:
    """E_2..E_L [L-1, R] and their gradients (S, J_mid, J_out) by autograd, from Appendix B directly."""
    with torch.enable_grad():
        S, _, J_mid, J_out = (t.detach().requires_grad_(True) for t in state)
        R = S.shape[1]
        inputs, targets = list(S.unbind(0)), [*list(S.unbind(0))[1:], labels.expand(R, -1, -1)]
        weights = [*J_mid.unbind(0), J_out]
        energies = torch.stack([torch.linalg.vector_norm(y - torch.tanh(x @ J.transpose(1, 2)), dim=(1, 2))
                                for x, y, J in zip(inputs, targets, weights)])
        grads = torch.autograd.grad(energies.sum(), (S, J_mid, J_out), allow_unused=True)
    return energies.detach(), tuple(torch.zeros_like(t) if g is None else g for t, g in zip((S, J_mid, J_out), grads))


def reference_first_layer(S: Tensor, fields: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """E_1 [R], dE_1/dS_1 [R, M, N] and dE_1/dh [M, R*N] (the d_1 of `UpperLayers.first_layer`) by
    autograd, for layer 1's fields h [M, R*N] (a replica with E_1 = 0 gets zero gradients)."""
    n_hidden, R, M, N = S.shape
    with torch.enable_grad():
        S_1, h = S[0].detach().requires_grad_(True), fields.detach().requires_grad_(True)
        energies = torch.linalg.vector_norm(S_1 - torch.tanh(h.view(M, R, N)).transpose(0, 1), dim=(1, 2))
        weights = (energies > 0).to(energies.dtype)  # the subgradient 0 where E = 0
        g_S, g_h = torch.autograd.grad((energies * weights).sum(), (S_1, h))
    return energies.detach(), g_S, g_h


PROBE_TOLERANCE = 1e-12
"""Relative to each result's largest entry, in float64: round-off (~1e-16 per operation, over
sums of up to a few hundred terms here) with a wide margin; a wrong index or term is O(1)."""


def on_threads(threads: int, run: Callable[[], None]) -> None:
    """run() with torch's intra-op threads, and so the kernels', set to ``threads``."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        run()
    finally:
        torch.set_num_threads(previous)


def upper_kernel_mismatch(kernel: UpperLayers) -> str | None:
    """The first probe on which ``kernel`` and `reference_upper_layers` (layers 2..L) or
    `reference_first_layer` (layer 1 from its fields) differ beyond PROBE_TOLERANCE (None: they agree
    on all). Probes: widths below, at and above a vector (5, 16, 21), odd M, one and several hidden
    layers, a replica whose last layer and one whose first layer is satisfied (zero residual: no
    force, no NaN), one thread and several."""
    g = torch.Generator().manual_seed(0)
    dtype = torch.float64
    for n_hidden, R, M, N, n_labels, threads in ((1, 2, 9, 5, 2, 1), (3, 3, 37, 16, 2, 2), (2, 2, 13, 21, 3, 2)):
        def uniform(*shape: int, scale: float = 1.0) -> Tensor:
            return (torch.rand(*shape, generator=g, dtype=dtype) * 2 - 1) * scale

        S, J_mid, J_out = uniform(n_hidden, R, M, N), uniform(n_hidden - 1, R, N, N), uniform(R, n_labels, N)
        fields = uniform(M, R * N, scale=2.0)
        J_out[0] = 0  # replica 0's last layer satisfied exactly: tanh(0) = 0 = its labels
        fields[:, -N:], S[0, -1] = 0, 0  # the last replica's first layer too: S_1 = 0 = tanh(0)
        labels = torch.zeros(M, n_labels, dtype=dtype)
        state = (S, torch.empty(R, N, 1, dtype=dtype), J_mid, J_out)
        grads = (torch.zeros_like(S), None, torch.empty_like(J_mid), torch.empty_like(J_out))
        first = torch.zeros_like(S)
        norms = torch.zeros(n_hidden + 1, R, dtype=dtype)
        scratch = torch.empty(threads * kernel.scratch_bytes(dtype, M, N, n_labels), dtype=torch.uint8)
        E_1, g_1, d_1 = reference_first_layer(S, fields)
        on_threads(threads, lambda: kernel.first_layer(S, fields, first, norms, need_forces=True))
        on_threads(threads, lambda: kernel(state, labels, grads, norms, scratch, need_forces=True))
        energies, (gS, gJ_mid, gJ_out) = reference_upper_layers(state, labels)
        for name, got, want in (("energies", norms[1:], energies), ("dE/dS", grads[0], gS),
                                ("dE/dJ_mid", grads[2], gJ_mid), ("dE/dJ_out", grads[3], gJ_out),
                                ("E_1", norms[0], E_1), ("dE_1/dS_1", first[0], g_1), ("d_1", fields, d_1)):
            if got.numel() and not (got - want).abs().max() <= PROBE_TOLERANCE * want.abs().max().clamp_min(1):
                return f"{name} at n_hidden={n_hidden}, M={M}, N={N}"
    return None


def verified_upper_kernel() -> UpperLayers | None:
    """The kernel the forces use: `checked_upper_kernel`, where it was built with AVX-512."""
    kernel = checked_upper_kernel()
    return kernel if kernel is not None and kernel.vectorised else None


def checked_upper_kernel() -> UpperLayers | None:
    """The compiled kernel if native kernels are on (read at each call), it builds, and its probe
    passes, on any CPU (the tests use it where the forces do not)."""
    return _checked_upper_kernel() if native.enabled() else None


@lru_cache(maxsize=1)
def _checked_upper_kernel() -> UpperLayers | None:
    """Built, loaded and checked once per process."""
    return native.load_checked(SOURCE, UpperLayers, upper_kernel_mismatch)
