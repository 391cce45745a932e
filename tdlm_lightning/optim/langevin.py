"""Underdamped Langevin dynamics as a ``torch.optim.Optimizer``, reusable on any model.

Each parameter is a particle position x, ``p.grad`` is read as dE/dx (force F = -p.grad), and
the optimizer owns the velocities and the random number generator, so a checkpoint of
``state_dict()`` resumes the same trajectory bit for bit. See docs/integrator.md.
"""

from __future__ import annotations

import math
import numbers
import os
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import torch
from torch import Tensor

from tdlm_lightning import native
from tdlm_lightning.optim import fused, philox
from tdlm_lightning.optim.noise import STREAMS, NoisePlan, NoiseSource, plan_of
from tdlm_lightning.optim.packing import FlatSpans, pack
from tdlm_lightning.optim.walls import Workspace, interior, reflect_, reflect_once_, reflect_workspace

__all__ = ["LangevinOptimizer"]

SCHEMES = ("baoa", "paper")
INIT_VELOCITIES = ("maxwell", "zero")


@dataclass(frozen=True)
class _Hyper:
    """The validated hyperparameters of one param group, read at every step."""

    dt: float
    temperature: float
    friction: float
    mass: float
    bounds: tuple[float, float] | None
    scheme: str

    def thermostat(self) -> tuple[float, float]:
        """(damping, noise std) of the velocity update v <- damping*v + std*xi."""
        kt, gamma, dt, m = self.temperature, self.friction, self.dt, self.mass
        if self.scheme == "baoa":
            # Exact Ornstein-Uhlenbeck step; expm1 keeps 1 - a^2 accurate for gamma*dt ~ 1e-5.
            return math.exp(-gamma * dt), math.sqrt(-math.expm1(-2.0 * gamma * dt) * kt / m)
        return 1.0 - gamma * dt / m, dt / m * math.sqrt(gamma * (2.0 - gamma) * kt)


def _real(group: dict[str, Any], key: str) -> float:
    value = group[key]
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{key} must be a finite real number, got {value!r}")
    return float(value)


def _parse_group(group: dict[str, Any]) -> _Hyper:
    """Validate one param group; every error names the offending key."""
    dt = _real(group, "dt")
    if dt <= 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    temperature = _real(group, "temperature")
    if temperature < 0:
        raise ValueError(f"temperature must be >= 0, got {temperature!r}")
    friction = _real(group, "friction")
    if friction < 0:
        raise ValueError(f"friction must be >= 0, got {friction!r}")
    mass = _real(group, "mass")
    if mass <= 0:
        raise ValueError(f"mass must be > 0, got {mass!r}")
    scheme = group["scheme"]
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    if scheme == "paper":
        if friction >= 2:
            raise ValueError(f"friction must be < 2 for scheme 'paper' (noise ~ sqrt(2 - friction)), got {friction!r}")
        if friction * dt / mass >= 2:
            raise ValueError(f"friction*dt/mass must be < 2 for scheme 'paper', got {friction * dt / mass!r}")
    bounds = group["bounds"]
    if bounds is not None:
        try:
            low, high = (float(b) for b in bounds)
        except (TypeError, ValueError):
            raise ValueError(f"bounds must be None or a pair (low, high), got {bounds!r}") from None
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ValueError(f"bounds must be finite with low < high, got {bounds!r}")
        bounds = (low, high)
    return _Hyper(dt, temperature, friction, mass, bounds, scheme)


_HYPER_KEYS = ("dt", "temperature", "friction", "mass", "bounds", "scheme")


def _group_key(group: dict[str, Any]) -> tuple | None:
    """A hashable fingerprint of a group's hyperparameters (types included), or None."""
    try:
        key = tuple((type(v), tuple(v) if isinstance(v, list) else v) for v in (group[k] for k in _HYPER_KEYS))
        hash(key)
    except TypeError:
        return None
    return key


def _by_dtype(tensors: list[Tensor]) -> dict[torch.dtype, list[int]]:
    """Indices of ``tensors`` grouped by dtype, in order of first appearance."""
    groups: dict[torch.dtype, list[int]] = {}
    for i, t in enumerate(tensors):
        groups.setdefault(t.dtype, []).append(i)
    return groups


def _add_(xs: list[Tensor], ys: list[Tensor], alpha: float, foreach: bool) -> None:
    """xs += alpha * ys, elementwise over the lists."""
    if foreach:
        torch._foreach_add_(xs, ys, alpha=alpha)
    else:
        for x, y in zip(xs, ys):
            x.add_(y, alpha=alpha)


def _mul_(xs: list[Tensor], c: float, foreach: bool) -> None:
    """xs *= c, elementwise over the list."""
    if foreach:
        torch._foreach_mul_(xs, c)
    else:
        for x in xs:
            x.mul_(c)


def _damp_and_kick_(vs: list[Tensor], noise: list[Tensor], damping: float, foreach: bool) -> None:
    """vs <- noise + damping * vs in one pass (the noise buffers are consumed)."""
    if foreach:
        torch._foreach_add_(noise, vs, alpha=damping)
        torch._foreach_copy_(vs, noise)
    else:
        for v, n in zip(vs, noise):
            torch.add(n, v, alpha=damping, out=v)


BOX_CHECK_ROW = 128
"""Row length of the CPU box check on large tensors: only rows holding a leaver are folded."""
BOX_CHECK_MIN_ROWS = 512
FOLD_CHUNK = 1 << 16
"""Elements folded per pass on CPU: the scratch of `reflect_once_` stays small (and in cache)."""
BRANCH_FREE_FOLD_CHUNK = 1 << 22
"""Elements per pass of the branch-free fold (CUDA, capturable) of a contiguous tensor: its three
scratch buffers stay this size (48 MB in float32) instead of three copies of the state. Large
enough that each pass is bandwidth-bound on a GPU rather than launch-bound."""


def _reflect_outside_(x: Tensor, v: Tensor, low: float, high: float, scratch: tuple[Tensor, Tensor]) -> None:
    """`reflect_` applied only where coordinates are not strictly inside (low, high), via host syncs.

    Bit-identical to `reflect_` on the whole tensor (which leaves interior elements unchanged).
    Minima and maxima (per row of `BOX_CHECK_ROW` elements on a large tensor) tell whether
    anything left the box and whether anything overshot by a box width or more. In the usual
    case (leavers, all within one width) `reflect_once_` folds, in chunks with ``scratch`` (two
    flat buffers of at least min(`FOLD_CHUNK`, x.numel()) elements), only the rows holding a
    leaver, or everything when those are many. Overshoots of a width or more, and NaNs (which
    fail every comparison), take the plain `reflect_`, as on CUDA. For CPU, where a sync costs
    nothing and a full-size kernel costs a lot.
    """
    flat_x, flat_v = x.view(-1), v.view(-1)
    n_rows = flat_x.numel() // BOX_CHECK_ROW
    if n_rows < BOX_CHECK_MIN_ROWS:
        rows = None
        x_min, x_max = (t.item() for t in torch.aminmax(flat_x))
    else:
        body = n_rows * BOX_CHECK_ROW
        rows = flat_x[:body].view(n_rows, BOX_CHECK_ROW), flat_v[:body].view(n_rows, BOX_CHECK_ROW)
        row_min, row_max = rows[0].amin(dim=1), rows[0].amax(dim=1)
        tail_x, tail_v = flat_x[body:], flat_v[body:]
        x_min, x_max = row_min.min().item(), row_max.max().item()
        if tail_x.numel():
            x_min, x_max = min(x_min, tail_x.min().item()), max(x_max, tail_x.max().item())
    if low < x_min and x_max < high:
        return
    width = high - low
    if not (low - width < x_min and x_max < high + width):  # a second bounce, or a NaN
        reflect_(x, v, low, high)
        return
    if rows is not None:
        leavers = torch.logical_or(row_min <= low, row_max >= high).nonzero().squeeze(1)
        if 4 * leavers.numel() <= n_rows:  # leavers in a few rows: fold those (and the tail)
            rows_x, rows_v = rows
            if leavers.numel():
                x_out, v_out = rows_x[leavers], rows_v[leavers]
                _fold_chunks(x_out.view(-1), v_out.view(-1), low, high, scratch)
                rows_x.index_copy_(0, leavers, x_out)
                rows_v.index_copy_(0, leavers, v_out)
            _fold_chunks(tail_x, tail_v, low, high, scratch)
            return
    _fold_chunks(flat_x, flat_v, low, high, scratch)


def _fold_chunks(x: Tensor, v: Tensor, low: float, high: float, scratch: tuple[Tensor, Tensor]) -> None:
    """`reflect_once_` over flat x, v in chunks of the scratch buffers' size."""
    chunk = scratch[0].numel()
    for start in range(0, x.numel(), chunk):
        xc, vc = x[start : start + chunk], v[start : start + chunk]
        n = xc.numel()
        reflect_once_(xc, vc, low, high, scratch[0][:n], scratch[1][:n])


PROBE_SIZE = 3 * 512 + 37
"""Elements per probe of the fused kernel's check: several of its blocks and a ragged end."""


def _probe(dtype: torch.dtype, seed: int) -> tuple[Tensor, Tensor, Tensor]:
    """Positions, velocities and gradients that leave the box by less and by more than its width,
    land on a wall, and carry a NaN: every branch of the walls."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(PROBE_SIZE, generator=g, dtype=torch.float64).mul_(2).sub_(1).mul_(0.999)
    speed = torch.tensor([1e-2, 1.0, 1e2, 3e2, 1e4], dtype=torch.float64)[torch.arange(PROBE_SIZE) % 5]
    v = torch.randn(PROBE_SIZE, generator=g, dtype=torch.float64) * speed
    grad = torch.randn(PROBE_SIZE, generator=g, dtype=torch.float64)
    x[7], v[7], grad[7] = 1.0, 0.0, 0.0
    grad[11] = math.nan
    return x.to(dtype), v.to(dtype), grad.to(dtype)


def _same(a: Tensor, b: Tensor) -> bool:
    """Equal element by element, NaN where the other is NaN."""
    nan = torch.isnan(a)
    return torch.equal(nan, torch.isnan(b)) and torch.equal(a.masked_fill(nan, 0), b.masked_fill(nan, 0))


def fused_step_mismatch(kernel: fused.FusedStep) -> str | None:
    """The first probe on which ``kernel`` and the eager step differ (None: bit-identical on all).

    Probes cover both schemes, with noise (from a buffer of either stream, and made in the kernel
    from the philox stream), damping only and neither, with and without walls, in float32 and
    float64, through `LangevinOptimizer.step` with the same generator.
    """
    for dtype in fused.DTYPES:
        for scheme in SCHEMES:
            for temperature, friction, stream in ((1e-3, 1.0, "philox"), (1e-3, 1.0, "torch"), (0.0, 1.0, "philox"),
                                                  (0.0, 0.0, "philox")):
                for bounds in ((-1.0, 1.0), None):
                    x, v, grad = _probe(dtype, seed=len(scheme) + int(1e3 * temperature))
                    results = []
                    for kernel_or_none in (None, kernel):
                        p = x.clone().requires_grad_(True)
                        p.grad = grad.clone()
                        opt = LangevinOptimizer([p], dt=1e-2, temperature=temperature, friction=friction,
                                                bounds=bounds, scheme=scheme, init_velocity="zero",
                                                generator=torch.Generator().manual_seed(3), prefetch_noise=False,
                                                fused_step=False, noise=stream)
                        opt.state[p]["velocity"].copy_(v)
                        opt._fused = kernel_or_none
                        opt.step()
                        results.append((p.detach(), opt.state[p]["velocity"]))
                    (x_eager, v_eager), (x_fused, v_fused) = results
                    if not (_same(x_eager, x_fused) and _same(v_eager, v_fused)):
                        return f"{dtype}, scheme {scheme!r}, temperature {temperature}, friction {friction}, " \
                               f"bounds {bounds}, {stream} noise"
    return None


@lru_cache(maxsize=1)
def verified_fused_step() -> fused.FusedStep | None:
    """The fused kernel if it builds and reproduces the eager step bit for bit here, else None (one warning)."""
    return native.load_checked(fused.SOURCE, fused.FusedStep, fused_step_mismatch)


def fused_step_problem() -> str | None:
    """Why `verified_fused_step` gave None, if it did."""
    return native.problem(fused.SOURCE)


@dataclass
class _PreparedStep:
    """A validated step: its key, noise plan and groups, and once bound to the noise buffers, its calls."""

    key: tuple | None
    noise_plan: NoisePlan
    groups: list[tuple[_Hyper, float, float, list[Tensor], list[Tensor]]]
    fused_calls: list[tuple[Tensor, Tensor, Tensor, Tensor | None, fused.StepParams]] | None = None
    eager_calls: list[tuple[_Hyper, float, list[Tensor], list[Tensor], list[Tensor], list[Tensor] | None]] | None = None
    bound_to: tuple[int, ...] | None = None
    in_kernel: bool | None = None  # whether the fused kernel makes all the noise itself (decided once)


class LangevinOptimizer(torch.optim.Optimizer):
    r"""Underdamped Langevin dynamics with optional elastic walls (k_B = 1, force = -p.grad).

    ``friction`` is a rate per unit time. Schemes, per step of length ``dt``:

    * ``"baoa"`` (default, OpenMM's LangevinMiddle): v += dt F/m; x += dt/2 v; v = a v +
      sqrt((1-a^2) kT/m) xi with a = exp(-friction dt); x += dt/2 v. The velocities sample
      exactly kT (m<v^2> = kT); harmonic positions too, at any stable dt.
    * ``"paper"`` (literal Appendix C): v += dt (F - friction v + sqrt(friction (2-friction) kT)
      xi)/m; x += dt v. Its velocity damping per step is 1 - friction dt/m but its noise
      variance is dt times smaller than the fluctuation-dissipation value, so a free particle
      relaxes to m<v^2> = kT dt (2-friction) / (2 - friction dt/m), about kT*dt, and a harmonic
      oscillator k x^2/2 to k<x^2> = kT dt (2-friction) / (2 - k dt^2 / (m (2 - friction dt/m))).

    With ``bounds=(low, high)`` positions are reflected specularly into the open interval after
    every drift (:func:`~tdlm_lightning.optim.walls.reflect_`). dt, temperature, friction, mass,
    bounds and scheme live in each param group and are re-read at every step (and re-validated
    whenever they change), so groups may differ and a scheduler may change them. Parameters whose ``grad`` is
    None are skipped entirely (position and velocity frozen), as torch optimizers do.

    Velocities are ``self.state[p]["velocity"]`` (Maxwell-Boltzmann at the group's kT, or zero,
    drawn at construction) from one ``torch.Generator`` on the parameters' device, seeded from
    the global torch RNG unless given. ``noise`` picks the stream of the thermostat's Gaussian
    noise: ``"philox"``, counter-based with a key drawn from that generator at construction
    (:mod:`~tdlm_lightning.optim.philox`: value e of step c is a function of key, c and e, made
    by a compiled fill ~2x faster than ``normal_`` on CPU, or by its torch twin with the same
    bits, 25-33x slower), or ``"torch"``, ``normal_`` on the generator. The default is philox on
    CPU where the compiled fill is available and the step is not ``capturable``, else torch. Both
    states (generator, and key and step counter) are saved by ``state_dict()``, and a loaded state
    brings its stream with it. Each step draws all its noise in one call per dtype into a
    preallocated flat buffer; with ``prefetch_noise`` (default: on CPU when another core is usable) large
    draws for the next step run on a worker thread during the caller's force evaluation, with
    the same stream (:class:`~tdlm_lightning.optim.noise.NoiseSource`). ``foreach=None`` uses
    the ``torch._foreach_*`` kernels on CUDA and a plain loop elsewhere; both give the same
    numbers. ``fused_step=None`` (default) updates contiguous CPU float32/64 parameters with a
    compiled one-pass kernel where it builds and reproduces the eager step bit for bit
    (:mod:`~tdlm_lightning.optim.fused`); ``False`` never, ``True`` requires it.
    ``capturable`` (default: on CUDA) makes every step the same sequence of device kernels, with
    no host synchronisation and no worker thread, so that it can be captured in a CUDA graph
    (:mod:`~tdlm_lightning.cuda_graph`): no fused kernel, no noise thread, the branch-free fold.
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict[str, Any]],
        dt: float,
        temperature: float,
        friction: float,
        mass: float = 1.0,
        bounds: tuple[float, float] | None = None,
        scheme: str = "baoa",
        init_velocity: str = "maxwell",
        generator: torch.Generator | None = None,
        foreach: bool | None = None,
        prefetch_noise: bool | None = None,
        fused_step: bool | None = None,
        capturable: bool | None = None,
        noise: str | None = None,
    ) -> None:
        if init_velocity not in INIT_VELOCITIES:
            raise ValueError(f"init_velocity must be one of {INIT_VELOCITIES}, got {init_velocity!r}")
        if foreach is not None and not isinstance(foreach, bool):
            raise ValueError(f"foreach must be None, True or False, got {foreach!r}")
        if prefetch_noise is not None and not isinstance(prefetch_noise, bool):
            raise ValueError(f"prefetch_noise must be None, True or False, got {prefetch_noise!r}")
        if fused_step is not None and not isinstance(fused_step, bool):
            raise ValueError(f"fused_step must be None, True or False, got {fused_step!r}")
        if capturable is not None and not isinstance(capturable, bool):
            raise ValueError(f"capturable must be None, True or False, got {capturable!r}")
        if noise is not None and noise not in STREAMS:
            raise ValueError(f"noise must be None or one of {STREAMS}, got {noise!r}")
        if capturable and (fused_step or prefetch_noise or noise == "philox"):
            which = "fused_step=True" if fused_step else "prefetch_noise=True" if prefetch_noise else "noise='philox'"
            raise ValueError(f"capturable=True excludes {which} (a CUDA graph cannot capture it)")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        defaults = dict(dt=dt, temperature=temperature, friction=friction, mass=mass, bounds=bounds, scheme=scheme)
        self._noise: NoiseSource | None = None
        self._device: torch.device | None = None
        super().__init__(params, defaults)
        if self._device is None:
            raise ValueError("params: no parameters in any group")
        if generator is None:
            generator = torch.Generator(device=self._device)
            generator.manual_seed(int(torch.randint(0, 2**62, ()).item()))
        elif generator.device != self._device:
            raise ValueError(f"generator is on {generator.device}, the params on {self._device}")
        self.capturable = self._device.type == "cuda" if capturable is None else capturable
        if prefetch_noise is None:  # a worker thread pays off where another core is free
            prefetch_noise = self._device.type == "cpu" and len(os.sched_getaffinity(0)) > 1 and not self.capturable
        if noise is None:  # the counter-based stream where it is compiled and no CUDA graph must capture the draw
            noise = "philox" if self._device.type == "cpu" and not self.capturable and philox.verified_philox() else "torch"
        self._noise = NoiseSource(generator, self._device, prefetch=prefetch_noise, stream=noise)
        self._prepared: _PreparedStep | None = None
        self._init_velocity = init_velocity
        self._foreach = self._device.type == "cuda" if foreach is None else foreach
        self._work: dict[Tensor, Workspace] = {}
        self._flat_work: dict[tuple[torch.dtype, torch.device], Workspace] = {}
        self._scratch: dict[torch.dtype, tuple[Tensor, Tensor]] = {}
        self._spans = FlatSpans()
        self._parsed: dict[tuple, tuple[_Hyper, float, float]] = {}
        # On CPU a min/max pass (and its free host sync) lets the reflection be skipped when no
        # coordinate left the box; on an accelerator (or capturable) the branch-free fold runs always.
        self._check_box = self._device.type == "cpu" and not self.capturable
        self._fused = self._fused_kernel(fused_step)
        self._fused_params: dict[tuple, fused.StepParams] = {}
        for group in self.param_groups:
            self._init_velocities(group)

    def _fused_kernel(self, wanted: bool | None) -> fused.FusedStep | None:
        """The checked one-pass CPU kernel when ``fused_step`` asks for it (None: where available)."""
        if wanted is False or (wanted is None and (self._device.type != "cpu" or self.capturable
                                                    or not native.enabled())):
            return None
        if self._device.type != "cpu":
            raise ValueError(f"fused_step=True needs CPU parameters, got {self._device}")
        kernel = verified_fused_step()
        if kernel is None and wanted:
            raise RuntimeError(f"fused_step=True but the fused kernel is unavailable: {fused_step_problem()}")
        return kernel

    @property
    def uses_fused_step(self) -> bool:
        """Whether contiguous CPU parameters are updated by the compiled one-pass kernel."""
        return self._fused is not None

    @property
    def generator(self) -> torch.Generator:
        """The generator that draws all velocities (and the noise, for the torch stream; any draw
        ahead of time is undone)."""
        assert self._noise is not None
        return self._noise.generator

    @property
    def noise_path(self) -> str:
        """Where the last step's noise came from (for reports): "made inside the fused step",
        "drawn ahead on a worker thread", "drawn in the step", "none" (kT = 0) or "no step yet"."""
        prepared = self._prepared
        if prepared is None:
            return "no step yet"
        if not prepared.noise_plan:
            return "none"
        if prepared.in_kernel:
            return "made inside the fused step"
        return "drawn ahead on a worker thread" if self._noise.prefetches(prepared.noise_plan) else "drawn in the step"

    @property
    def prefetches_noise(self) -> bool:
        """Whether steps draw the next step's noise on a worker thread, which then keeps a core busy
        beside the caller: prefetching is on and the noisy parameters hold at least
        `optim.noise.PREFETCH_MIN_NUMEL` numbers. A function of the groups alone, known before the first step."""
        assert self._noise is not None
        noisy = sum(p.numel() for group in self.param_groups if self._plan(group)[2] > 0 for p in group["params"])
        return self._noise.prefetches_numel(noisy)

    @property
    def noise_stream(self) -> str:
        """Which noise stream the steps draw: "philox" (counter-based) or "torch" (``normal_``)."""
        assert self._noise is not None
        return self._noise.stream

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Validate and add a group; after construction its velocities are drawn at once."""
        hyper = _parse_group({**self.defaults, **param_group})
        super().add_param_group(param_group)
        group = self.param_groups[-1]
        group["bounds"] = hyper.bounds
        if self._device is None and group["params"]:
            self._device = group["params"][0].device
        bad = [p for p in group["params"] if not p.is_floating_point() or p.device != self._device]
        if bad:
            self.param_groups.pop()
            raise ValueError(
                f"params must be floating point and all on one device ({self._device}; one generator), "
                f"got {bad[0].dtype} on {bad[0].device}"
            )
        if self._noise is not None:
            self._init_velocities(group)

    def _maxwell(self, p: Tensor, group: dict[str, Any]) -> Tensor:
        hyper = _parse_group(group)
        v = torch.randn(p.shape, generator=self.generator, dtype=p.dtype, device=p.device)
        return v.mul_(math.sqrt(hyper.temperature / hyper.mass))

    def _init_velocities(self, group: dict[str, Any]) -> None:
        for p in group["params"]:
            if "velocity" not in self.state[p]:
                if self._init_velocity == "maxwell":
                    self.state[p]["velocity"] = self._maxwell(p, group)
                else:
                    self.state[p]["velocity"] = torch.zeros(p.shape, dtype=p.dtype, device=p.device)
        self._pack_velocities(group)

    def _pack_velocities(self, group: dict[str, Any]) -> None:
        """Lay a group's velocities back to back (per dtype), so packed parameters get one-kernel updates."""
        params = group["params"]
        for idx in _by_dtype(params).values():
            for i, v in zip(idx, pack([self.state[params[i]]["velocity"] for i in idx])):
                self.state[params[i]]["velocity"] = v

    @torch.no_grad()
    def resample_velocities(self) -> None:
        """Draw fresh Maxwell-Boltzmann velocities with each parameter's CURRENT shape."""
        self._work.clear()
        for group in self.param_groups:
            for p in group["params"]:
                self.state[p]["velocity"] = self._maxwell(p, group)
            self._pack_velocities(group)

    def _velocity(self, p: Tensor) -> Tensor:
        v = self.state[p]["velocity"]
        if v.shape != p.shape:
            raise RuntimeError(
                f"velocity shape {tuple(v.shape)} != parameter shape {tuple(p.shape)}: "
                "call resample_velocities() after reshaping parameters"
            )
        return v

    def _plan(self, group: dict[str, Any]) -> tuple[_Hyper, float, float]:
        """(hyper, damping, noise std) of a group, validated once per distinct set of values."""
        key = _group_key(group)
        plan = self._parsed.get(key) if key is not None else None
        if plan is None:
            hyper = _parse_group(group)
            plan = (hyper, *hyper.thermostat())
            if key is not None:
                self._parsed[key] = plan
        return plan

    def _fold_scratch(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Two flat scratch buffers for folding x on CPU, shared by all parameters of its dtype."""
        need = min(x.numel(), FOLD_CHUNK)
        scratch = self._scratch.get(x.dtype)
        if scratch is None or scratch[0].numel() < need:
            scratch = self._scratch[x.dtype] = (torch.empty(need, dtype=x.dtype), torch.empty(need, dtype=x.dtype))
        return scratch

    def _reflect_in_chunks_(self, x: Tensor, v: Tensor, low: float, high: float) -> None:
        """The branch-free `reflect_` over contiguous x, v in passes of at most
        `BRANCH_FREE_FOLD_CHUNK` elements, with one flat workspace per dtype and device
        (elementwise, so the numbers are those of one pass)."""
        key = (x.dtype, x.device)
        work = self._flat_work.get(key)
        if work is None or work[0].numel() < min(x.numel(), BRANCH_FREE_FOLD_CHUNK):
            work = self._flat_work[key] = reflect_workspace(x.new_empty(min(x.numel(), BRANCH_FREE_FOLD_CHUNK)))
        flat_x, flat_v, chunk = x.view(-1), v.view(-1), work[0].numel()
        for start in range(0, flat_x.numel(), chunk):
            xc = flat_x[start : start + chunk]
            n = xc.numel()
            reflect_(xc, flat_v[start : start + chunk], low, high, work=(work[0][:n], work[1][:n], work[2][:n]))

    def _workspace(self, p: Tensor) -> Workspace:
        work = self._work.get(p)
        if work is None or work[0].shape != p.shape or work[0].dtype != p.dtype:
            work = self._work[p] = reflect_workspace(p)
        return work

    def _step_key(self) -> tuple | None:
        """What a prepared step depends on: group values and every tensor's identity and layout.

        The prepared calls hold the tensors they update, so no address in the key can be
        reused by another tensor while the key is cached. None (no caching) for unhashable values.
        """
        key: list[Any] = []
        for group in self.param_groups:
            values = _group_key(group)
            if values is None:
                return None
            key.append(values)
            for p in group["params"]:
                g = p.grad
                v = self.state[p].get("velocity")
                key.append(None if g is None else (
                    p.data_ptr(), p.dtype, p.shape, p.stride(), g.data_ptr(), g.dtype, g.shape, g.stride(),
                    None if v is None else (v.data_ptr(), v.shape, v.stride())))
        return tuple(key)

    def capture_key(self) -> tuple | None:
        """What a step captured in a CUDA graph depends on: `_step_key` and the noise buffers'
        addresses; None when the step is not capturable or its key cannot be formed."""
        key = self._step_key() if self.capturable else None
        return None if key is None else (key, tuple(b.data_ptr() for b in self._noise.buffers()))

    def _prepare(self, key: tuple | None) -> _PreparedStep:
        """Validate every group and parameter (before the generator advances) and plan the noise."""
        groups = []
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if params:
                groups.append((*self._plan(group), params, [self._velocity(p) for p in params]))
        noisy = [(p, std) for _, _, std, params, _ in groups if std > 0 for p in params]
        by_dtype = _by_dtype([p for p, _ in noisy])
        plan = plan_of([(noisy[i][0].dtype, noisy[i][0].numel(), noisy[i][1]) for idx in by_dtype.values() for i in idx])
        return _PreparedStep(key, plan, groups)

    def _bind(self, prepared: _PreparedStep, buffers: dict[torch.dtype, Tensor] | None) -> bool:
        """Cut the noise buffers into per-parameter views and split the work into fused and eager calls.

        With ``buffers=None`` the fused kernel is to make the noise itself (philox stream): each call
        is told where its values start in the step's stream. That works only if every noisy tensor
        goes to the kernel; if one does not, nothing is bound and False is returned."""
        views: dict[int, Tensor] = {}  # id(param) -> its noise
        firsts: dict[int, int] = {}  # id(param) -> its first value in the step's stream (plan order)
        first = 0
        for dtype, segments in prepared.noise_plan:
            noisy = [p for _, _, std, params, _ in prepared.groups if std > 0 for p in params if p.dtype == dtype]
            for p, (numel, _) in zip(noisy, segments):
                firsts[id(p)], first = first, first + numel
            if buffers is not None:
                for p, chunk in zip(noisy, buffers[dtype].split([n for n, _ in segments])):
                    views[id(p)] = chunk.view(p.shape)
        fused_calls, eager_calls = [], []
        for hyper, damping, std, params, velocities in prepared.groups:
            for idx in _by_dtype(params).values():
                xs, vs, grads, noise = self._flat_or_lists(
                    [params[i] for i in idx], [velocities[i] for i in idx], [params[i].grad for i in idx],
                    [views[id(params[i])] for i in idx] if std > 0 and buffers is not None else None)
                rest = []
                for i, (x, v, g) in enumerate(zip(xs, vs, grads)):
                    n = None if noise is None else noise[i]
                    if self._fused is not None and fused.FusedStep.accepts([x, v, g] if n is None else [x, v, g, n]):
                        made_here = std > 0 and buffers is None
                        step_params = self._step_params(hyper, damping, n is not None or made_here, x.dtype)
                        if made_here:  # the first tensor of a span (or the tensor) owns its first value
                            step_params = self._philox_params(step_params, std, firsts[id(params[idx[i]])])
                        fused_calls.append((x, v, g, n, step_params))
                    elif std > 0 and buffers is None:
                        return False
                    else:
                        rest.append((x, v, g, n))
                if rest:
                    xs, vs, grads, ns = (list(t) for t in zip(*rest))
                    eager_calls.append((hyper, damping, xs, vs, grads, None if noise is None else ns))
        prepared.fused_calls, prepared.eager_calls = fused_calls, eager_calls
        prepared.bound_to = () if buffers is None else tuple(b.data_ptr() for b in buffers.values())
        return True

    def _philox_params(self, base: fused.StepParams, std: float, first: int) -> fused.StepParams:
        """``base`` (a noisy step's description) with the kernel making its noise: values from ``first``
        on of the philox stream (the counter is set at each step)."""
        params = fused.StepParams.from_buffer_copy(base)
        params.thermostat = fused.THERMOSTAT_PHILOX
        params.noise_std, params.noise_first = std, first
        params.noise_key0, params.noise_key1 = self._noise.key
        return params

    def _noise_in_kernel(self, prepared: _PreparedStep) -> bool:
        """Let the fused kernel make this step's noise (no buffer, no separate pass) where the
        stream is philox, nothing is drawn ahead, and every noisy tensor is fused; binds if so."""
        if self._fused is None or self._noise.stream != "philox" or self._noise.prefetches(prepared.noise_plan):
            return False
        return self._bind(prepared, None)

    @torch.no_grad()
    def step(self, closure: Callable[[], Any] | None = None) -> Any:
        """Advance every parameter with a gradient by one Langevin step of length dt.

        The validated plan of a step is kept while the groups' values and the tensors' layouts
        stay the same (`_step_key`), so a step costs one noise draw and the update kernels.
        """
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        key = self._step_key()
        prepared = self._prepared
        if prepared is None or key is None or prepared.key != key:
            prepared = self._prepared = self._prepare(key)
        if prepared.in_kernel is None:
            prepared.in_kernel = bool(prepared.noise_plan) and self._noise_in_kernel(prepared)
        if prepared.in_kernel:
            counter = self._noise.counter
            for *_, params in prepared.fused_calls:
                params.noise_counter = counter
        else:  # all the noise of this step in one draw (per dtype)
            buffers = self._noise.draw(prepared.noise_plan) if prepared.noise_plan else {}
            if prepared.bound_to != tuple(b.data_ptr() for b in buffers.values()):
                self._bind(prepared, buffers)
        for x, v, g, n, params in prepared.fused_calls:
            self._fused(x, v, g, n, params)
        for call in prepared.eager_calls:
            self._update(*call)
        if prepared.noise_plan:
            self._noise.consumed(prepared.noise_plan)  # the next step's noise may be drawn from now on
        if key is None:
            self._prepared = None  # its tensors could change unseen
        return loss

    def _flat_or_lists(
        self, xs: list[Tensor], vs: list[Tensor], grads: list[Tensor], noise: list[Tensor] | None
    ) -> tuple[list[Tensor], list[Tensor], list[Tensor], list[Tensor] | None]:
        """One flat span each when positions, velocities, gradients and noise are all packed in order.

        The update is elementwise, so the span gives the numbers of the per-tensor loop with a
        quarter (for four tensors) of the kernels; otherwise the lists are returned unchanged.
        """
        if len(xs) == 1:
            return xs, vs, grads, noise
        spans = [self._spans(ts) for ts in (xs, vs, grads, *([noise] if noise is not None else []))]
        if any(span is None for span in spans):
            return xs, vs, grads, noise
        return [spans[0]], [spans[1]], [spans[2]], [spans[3]] if noise is not None else None

    def _update(
        self,
        hyper: _Hyper,
        damping: float,
        xs: list[Tensor],
        vs: list[Tensor],
        grads: list[Tensor],
        noise: list[Tensor] | None,
    ) -> None:
        """The eager step of ``hyper.scheme`` on tensors of one dtype; ``noise`` is already scaled by its std."""
        foreach = self._foreach

        def thermostat() -> None:
            if noise is not None:
                _damp_and_kick_(vs, noise, damping, foreach)
            elif damping != 1.0:
                _mul_(vs, damping, foreach)

        def drift(h: float) -> None:
            _add_(xs, vs, h, foreach)
            if hyper.bounds is not None:
                low, high = hyper.bounds
                for x, v in zip(xs, vs):
                    if not (x.is_contiguous() and v.is_contiguous()):
                        reflect_(x, v, low, high, work=self._workspace(x))
                    elif self._check_box:
                        _reflect_outside_(x, v, low, high, self._fold_scratch(x))
                    else:
                        self._reflect_in_chunks_(x, v, low, high)

        if hyper.scheme == "baoa":
            _add_(vs, grads, -hyper.dt / hyper.mass, foreach)
            drift(hyper.dt / 2)
            thermostat()
            drift(hyper.dt / 2)
        else:
            thermostat()
            _add_(vs, grads, -hyper.dt / hyper.mass, foreach)
            drift(hyper.dt)

    def _step_params(self, hyper: _Hyper, damping: float, noisy: bool, dtype: torch.dtype) -> fused.StepParams:
        """The fused kernel's description of one step (cached per group values and dtype)."""
        key = (hyper, damping, noisy, dtype)
        params = self._fused_params.get(key)
        if params is None:
            low, high = hyper.bounds if hyper.bounds is not None else (-math.inf, math.inf)
            lo_in, hi_in = interior(low, high, dtype) if hyper.bounds is not None else (low, high)
            thermostat = (fused.THERMOSTAT_NOISE if noisy
                          else fused.THERMOSTAT_DAMP if damping != 1.0 else fused.THERMOSTAT_NONE)
            drift = hyper.dt / 2 if hyper.scheme == "baoa" else hyper.dt
            params = self._fused_params[key] = fused.StepParams(
                fused.SCHEMES[hyper.scheme], thermostat, hyper.bounds is not None, -hyper.dt / hyper.mass, drift,
                damping, low, high, lo_in, hi_in)
        return params

    def kinetic_energy(self) -> Tensor:
        """Sum of m v^2 / 2 over all parameters, a 0-dim tensor on their device (no host sync)."""
        terms = [
            0.5 * _parse_group(group).mass * self.state[p]["velocity"].square().sum()
            for group in self.param_groups
            for p in group["params"]
        ]
        return sum(terms[1:], terms[0])

    def kinetic_temperature(self) -> Tensor:
        """2 KE / (number of degrees of freedom), the instantaneous kinetic kT."""
        dof = sum(self.state[p]["velocity"].numel() for group in self.param_groups for p in group["params"])
        return 2.0 * self.kinetic_energy() / dof

    def state_dict(self) -> dict[str, Any]:
        """The torch optimizer state plus the generator state and the noise stream's, for an exact resume."""
        state = super().state_dict()
        state["generator"] = self._noise.get_state()
        stream = self._noise.stream_state()
        if stream is not None:
            state["noise_stream"] = stream
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore velocities, groups, the generator and the noise stream the state was saved with
        (a state without ``noise_stream`` continues the torch stream), so the noise sequence continues."""
        state_dict = dict(state_dict)
        if "generator" not in state_dict:
            raise ValueError("state_dict has no 'generator' entry: not saved by a LangevinOptimizer")
        generator_state = state_dict.pop("generator")
        stream = state_dict.pop("noise_stream", None)
        if stream is not None and self.capturable:
            raise ValueError("state_dict continues the 'philox' noise stream, which a capturable optimizer cannot draw")
        if stream is not None and self._device.type == "cpu" and philox.verified_philox() is None:
            warnings.warn("continuing the 'philox' noise stream without its compiled fill "
                          f"({philox.native.problem(philox.SOURCE) or 'TDLM_NATIVE=0'}): its torch version gives "
                          "the same numbers 25-33x slower than normal_", RuntimeWarning, stacklevel=2)
        super().load_state_dict(state_dict)
        for group in self.param_groups:
            self._pack_velocities(group)
        self._noise.set_state(generator_state)
        self._noise.set_stream(stream)
        self._prepared = None  # its calls may hold the old stream's key
