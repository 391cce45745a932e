"""Underdamped Langevin dynamics as a ``torch.optim.Optimizer``, reusable on any model.

Each parameter is a particle position x, ``p.grad`` is read as dE/dx (force F = -p.grad), and
the optimizer owns the velocities and the random numbers, so a checkpoint of ``state_dict()``
resumes the same trajectory bit for bit. The step itself is `tdlm_lightning.md.functional`;
what the flags resolve to is `tdlm_lightning.md.flags`; the state's round trips (state_dict,
deepcopy, pickle) are `tdlm_lightning.md.optimizer_state`. See docs/integrator.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import Tensor

from tdlm_lightning.md import fused as fused_op
from tdlm_lightning.md import functional
from tdlm_lightning.md.flags import Flags
from tdlm_lightning.md.hyper import Hyper, fingerprint, parse
from tdlm_lightning.md.noise import NoiseSource
from tdlm_lightning.md.optimizer_state import StateRoundTrips
from tdlm_lightning.md.packing import FlatSpans
from tdlm_lightning.md.plan import Plan, layout_key, make_plan, pack_velocities
from tdlm_lightning.md.walls import Scratch

__all__ = ["INIT_VELOCITIES", "LangevinOptimizer"]

INIT_VELOCITIES = ("maxwell", "zero")
HYPER_CACHE_SIZE = 64  # distinct validated group values kept


class LangevinOptimizer(StateRoundTrips, torch.optim.Optimizer):
    r"""Underdamped Langevin dynamics with optional elastic walls (k_B = 1, force = -p.grad).

    ``friction`` is a rate per unit time; ``scheme`` is ``"baoa"`` (default, OpenMM's
    LangevinMiddle splitting, which samples kT exactly at any dt) or ``"paper"`` (the literal
    Appendix C update, which samples about kT*dt). With ``bounds=(low, high)`` positions are
    reflected specularly into the open interval after every drift
    (:func:`~tdlm_lightning.md.walls.reflect_`). docs/conventions.md ("Time and friction",
    "The integrator", "Walls") gives the updates and what they sample. dt,
    temperature, friction, mass, bounds and scheme live in each param group and are re-read at
    every step (validated whenever they change), so groups may differ and a schedule (`md.schedule`) may change
    them. Parameters whose ``grad`` is None are skipped (position and velocity frozen); a group
    without parameters is kept and does nothing.

    Parameters are float32 or float64, dense, on one device. The state (the ``generator``, seeded
    from the global torch RNG at construction unless given, the noise stream's key, and the
    velocities ``self.state[p]["velocity"]``, Maxwell-Boltzmann at the group's kT or zero per
    ``init_velocity``, packed like the parameters, `~tdlm_lightning.md.packing`) is made at
    construction, or at the first step where the parameters are still on the meta device. ``noise``
    is the thermostat's stream (`~tdlm_lightning.md.noise`): ``"philox"`` or ``"torch"``; ``fused``
    (the compiled one-pass step, `~tdlm_lightning.md.fused`), ``foreach`` (the foreach ops; default
    on CUDA) and ``capturable`` (no host reads, so that CUDA graphs can capture steps; default on
    CUDA) choose how steps are computed: `~tdlm_lightning.md.flags` gives their defaults. All paths
    give the same numbers on CPU.
    """

    def __init__(self, params: Iterable[Tensor] | Iterable[dict[str, Any]], dt: float, temperature: float,
                 friction: float, mass: float = 1.0, bounds: tuple[float, float] | None = None, scheme: str = "baoa",
                 *, init_velocity: str = "maxwell", generator: torch.Generator | None = None, noise: str | None = None,
                 foreach: bool | None = None, fused: bool | None = None, capturable: bool | None = None) -> None:
        if init_velocity not in INIT_VELOCITIES:
            raise ValueError(f"init_velocity must be one of {INIT_VELOCITIES}, got {init_velocity!r}")
        self._flags = Flags(noise, foreach, fused, capturable)
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        self._init_velocity = init_velocity
        self._given_generator = generator
        self._device: torch.device | None = None
        self._noise: NoiseSource | None = None
        self._fused = False
        self.capturable = capturable
        self._clear_caches()
        super().__init__(params, dict(dt=dt, temperature=temperature, friction=friction, mass=mass, bounds=bounds,
                                      scheme=scheme))
        self._seed = None if generator is not None else int(torch.randint(0, 2**62, ()).item())
        self._register_own_hooks()
        self._materialize()

    def _clear_caches(self) -> None:
        """Forget what steps keep from step to step (none of it is state)."""
        self._hypers: dict[tuple, Hyper] = {}
        self._scratch = Scratch()
        self._spans = FlatSpans()
        self._plan: Plan | None = None

    def _materialize(self) -> bool:
        """Make the generator, the noise stream and the velocities, once the parameters are on a
        device (not meta); whether the state exists now. The generator's draws come in one order:
        the philox key, then each group's velocities."""
        if self._noise is not None:
            return True
        devices = {p.device for group in self.param_groups for p in group["params"]}
        if len(devices) > 1:  # a meta parameter swapped for a real one while others stay meta
            raise ValueError(f"params must all be on one device (one generator), got {sorted(map(str, devices))}")
        self._device = devices.pop() if devices else None
        if self._device is None or self._device.type == "meta":
            return False
        generator = self._given_generator
        if generator is None:
            generator = torch.Generator(device=self._device)
            generator.manual_seed(self._seed)
        elif generator.device != self._device:
            raise ValueError(f"generator is on {generator.device}, the params on {self._device}")
        resolved = self._flags.resolve(self._device)
        self.capturable, self._fused = resolved.capturable, resolved.fused
        self._noise = NoiseSource(generator, resolved.stream)
        for group in self.param_groups:
            self._init_velocities(group)
        return True

    def _dematerialize(self, seed: int) -> None:
        """Drop the state, to be made again from ``seed`` (a state_dict saved before it existed)."""
        self._seed, self._noise, self.capturable = seed, None, self._flags.capturable
        if self._given_generator is not None:
            self._given_generator.manual_seed(seed)
        self.state.clear()
        self._plan = None

    @property
    def fused(self) -> bool:
        """Whether steps run the compiled one-pass op (`tdlm_lightning.md.fused`)."""
        self._materialize()
        return self._fused

    @property
    def generator(self) -> torch.Generator | None:
        """The generator of the velocities, the philox key and the torch stream's noise (None while
        the parameters are on the meta device and no generator was given)."""
        return self._noise.generator if self._materialize() else self._given_generator

    @property
    def philox_state(self) -> Tensor | None:
        """The philox stream's state on the device, [key0, key1, counter], where the Triton kernels read
        it (a kernel that makes this optimizer's noise elsewhere reads it there); else None."""
        if not self._materialize() or self._noise.philox is None:
            return None
        return self._noise.philox.words

    @property
    def noise_stream(self) -> str | None:
        """The stream of the thermostat's noise: "philox" or "torch" (None while it depends on the
        device the meta parameters will be given)."""
        return self._noise.stream if self._materialize() else self._flags.noise

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Validate and add a group; once the state exists its velocities are drawn at once."""
        hyper = parse({**self.defaults, **param_group})
        super().add_param_group(param_group)
        group = self.param_groups[-1]
        group["bounds"] = hyper.bounds
        device = self._device if self._device is not None or not group["params"] else group["params"][0].device
        bad = [p for p in group["params"] if p.dtype not in fused_op.DTYPES or p.device != device]
        if bad:
            self.param_groups.pop()
            what = "float16/bfloat16 would round its small per-step updates away" if bad[0].is_floating_point() \
                else "positions and velocities are real numbers"
            raise ValueError(f"params must be float32 or float64 ({what}) and all on one device ({device}; one "
                             f"generator), got {bad[0].dtype} on {bad[0].device}")
        self._device = device
        if self._noise is not None:
            self._init_velocities(group)
        elif hasattr(self, "_seed"):  # after construction: the first parameters may have come with this group
            self._materialize()

    def _hyper(self, group: dict[str, Any]) -> Hyper:
        """A group's hyperparameters, validated once per distinct set of values."""
        key = fingerprint(group)
        hyper = self._hypers.get(key) if key is not None else None
        if hyper is None:
            hyper = parse(group)
            if key is not None:
                if len(self._hypers) >= HYPER_CACHE_SIZE:  # a temperature schedule makes new values every step
                    self._hypers.clear()
                self._hypers[key] = hyper
        return hyper

    def _maxwell(self, p: Tensor, group: dict[str, Any]) -> Tensor:
        hyper = self._hyper(group)
        v = torch.randn(p.shape, generator=self.generator, dtype=p.dtype, device=p.device)
        return v.mul_(math.sqrt(hyper.temperature / hyper.mass))

    def _init_velocities(self, group: dict[str, Any]) -> None:
        for p in group["params"]:
            if "velocity" not in self.state[p]:
                self.state[p]["velocity"] = (self._maxwell(p, group) if self._init_velocity == "maxwell"
                                             else torch.zeros(p.shape, dtype=p.dtype, device=p.device))
        pack_velocities(group, self.state)

    def _require_state(self, what: str) -> None:
        """A clear error where the state cannot be made yet (parameters on the meta device)."""
        if not self._materialize() and self._device is not None:
            raise RuntimeError(f"{what}: the parameters are on the meta device; materialize them first "
                               "(e.g. module.to_empty(device=...)), then the state is made")

    @torch.no_grad()
    def resample_velocities(self) -> None:
        """Draw fresh Maxwell-Boltzmann velocities with each parameter's CURRENT shape."""
        self._require_state("resample_velocities")
        for group in self.param_groups:
            for p in group["params"]:
                self.state[p]["velocity"] = self._maxwell(p, group)
            pack_velocities(group, self.state)

    def zero_grad(self, set_to_none: bool = True) -> None:
        """torch's zero_grad; with ``set_to_none`` the prepared step lets go of the old gradients."""
        super().zero_grad(set_to_none)
        if set_to_none:
            self._plan = None

    def _prepare(self) -> tuple[Plan, tuple | None]:
        """This step's plan (the previous one while nothing it depends on changed) and its key."""
        try:
            key = layout_key(self.param_groups, self.state)
            if self._plan is None or key is None or self._plan.key != key:
                self._plan = make_plan(self.param_groups, self.state, self._hyper, self._spans, key)
        except RuntimeError:
            self._refuse_odd_grads()
            raise
        return self._plan, key

    def _refuse_odd_grads(self) -> None:
        for i, p in enumerate(p for group in self.param_groups for p in group["params"]):
            if p.grad is not None and p.grad.layout != torch.strided:
                raise ValueError(f"parameter {i} has a sparse gradient ({p.grad.layout}): LangevinOptimizer "
                                 "integrates dense gradients only (p.grad = p.grad.to_dense())")

    @torch.no_grad()
    def step(self, closure: Callable[[], Any] | None = None) -> Any:
        """Advance every parameter with a gradient by one Langevin step of length dt."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        self._require_state("step")
        if self._noise is None:
            return loss  # no parameters at all: nothing to integrate
        plan, key = self._prepare()
        philox = self._noise.philox is not None
        views = iter(self._noise.draw(plan.segments)) if plan.segments and not philox else None
        for call in plan.calls:
            noise = None
            if call.hyper.noise_std > 0:
                noise = self._noise.philox_step(call.firsts) if philox else [next(views) for _ in call.xs]
            functional.step(call.hyper, call.xs, call.grads, call.vs, noise, foreach=self._flags.foreach,
                            fused=self._fused, capturable=self.capturable, scratch=self._scratch)
        if plan.segments and philox:
            self._noise.advance()
        if key is None:
            self._plan = None  # its tensors could change unseen
        return loss

    def capture_key(self) -> tuple | None:
        """What a step captured in a CUDA graph depends on: the tensors' layout and the noise
        buffers' addresses; None when the step is not capturable or its key cannot be formed."""
        if not self._materialize() or not self.capturable:
            return None
        key = layout_key(self.param_groups, self.state)
        return None if key is None else (key, tuple(b.data_ptr() for b in self._noise.buffers()))

    def kinetic_energy(self) -> Tensor:
        """Sum of m v^2 / 2 over all parameters, a 0-dim tensor on their device (no host sync)."""
        self._require_state("kinetic_energy")
        terms = [0.5 * self._hyper(group).mass * self.state[p]["velocity"].square().sum()
                 for group in self.param_groups for p in group["params"]]
        return sum(terms[1:], terms[0]) if terms else torch.zeros(())

    def kinetic_temperature(self) -> Tensor:
        """2 KE / (number of degrees of freedom), the instantaneous kinetic kT (0 without any)."""
        dof = sum(p.numel() for group in self.param_groups for p in group["params"])
        return 2.0 * self.kinetic_energy() / max(dof, 1)
