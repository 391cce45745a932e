"""Underdamped Langevin dynamics as a ``torch.optim.Optimizer``, reusable on any model.

Each parameter is a particle position x, ``p.grad`` is read as dE/dx (force F = -p.grad), and
the optimizer owns the velocities and the random numbers, so a checkpoint of ``state_dict()``
resumes the same trajectory bit for bit. The step itself is `tdlm_lightning.md.functional`.
See docs/integrator.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import Tensor

from tdlm_lightning.md import fused as fused_op
from tdlm_lightning.md import functional
from tdlm_lightning.md.hyper import Hyper, fingerprint, parse
from tdlm_lightning.md.noise import STREAMS, NoiseSource
from tdlm_lightning.md.packing import FlatSpans
from tdlm_lightning.md.philox import PhiloxStream
from tdlm_lightning.md.plan import Plan, layout_key, make_plan, pack_velocities
from tdlm_lightning.md.walls import Scratch

__all__ = ["INIT_VELOCITIES", "LangevinOptimizer"]

INIT_VELOCITIES = ("maxwell", "zero")
HYPER_CACHE_SIZE = 64  # distinct validated group values kept


def _flag(value: Any, name: str) -> None:
    if value is not None and not isinstance(value, bool):
        raise ValueError(f"{name} must be None, True or False, got {value!r}")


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
    every drift, any number of bounces (:func:`~tdlm_lightning.md.walls.reflect_`). dt,
    temperature, friction, mass, bounds and scheme live in each param group and are re-read at
    every step (validated whenever they change), so groups may differ and a schedule (`md.schedule`) may change
    them. Parameters whose ``grad`` is None are skipped (position and velocity frozen).

    Velocities are ``self.state[p]["velocity"]``, Maxwell-Boltzmann at the group's kT or zero
    (``init_velocity``), drawn from the optimizer's ``generator`` (seeded from the global torch
    RNG unless given), and packed back to back like the parameters (`~tdlm_lightning.md.packing`),
    so packed parameters take one update call over their flat span. ``noise`` is the stream of the
    thermostat's noise (`~tdlm_lightning.md.noise`): ``"philox"`` (made inside the compiled step;
    the default where that runs) or ``"torch"`` (``normal_`` on the generator; any device).
    ``fused=None`` runs the compiled one-pass step where it runs (`~tdlm_lightning.md.fused`: the
    CPU kernels, or the Triton kernels on CUDA) on float32/64 parameters and the step is not
    capturable; ``foreach=None`` uses the foreach ops on CUDA. ``capturable`` (default: on CUDA,
    unless ``fused=True`` or ``noise="philox"``) reads nothing on the host, so that steps can be
    captured in a CUDA graph (`~tdlm_lightning.lightning.cuda_graph`). All paths give the same
    numbers on CPU.
    """

    def __init__(self, params: Iterable[Tensor] | Iterable[dict[str, Any]], dt: float, temperature: float,
                 friction: float, mass: float = 1.0, bounds: tuple[float, float] | None = None, scheme: str = "baoa",
                 *, init_velocity: str = "maxwell", generator: torch.Generator | None = None, noise: str | None = None,
                 foreach: bool | None = None, fused: bool | None = None, capturable: bool | None = None) -> None:
        if init_velocity not in INIT_VELOCITIES:
            raise ValueError(f"init_velocity must be one of {INIT_VELOCITIES}, got {init_velocity!r}")
        for value, name in ((foreach, "foreach"), (fused, "fused"), (capturable, "capturable")):
            _flag(value, name)
        if noise is not None and noise not in STREAMS:
            raise ValueError(f"noise must be None or one of {STREAMS}, got {noise!r}")
        if capturable and (fused or noise == "philox"):
            raise ValueError(f"capturable=True excludes {'fused=True' if fused else 'noise=philox'} "
                             "(a CUDA graph cannot capture it)")
        if fused and foreach:
            raise ValueError("fused=True and foreach=True exclude each other")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        self._noise: NoiseSource | None = None
        self._device: torch.device | None = None
        self._hypers: dict[tuple, Hyper] = {}
        self._fused = False
        super().__init__(params, dict(dt=dt, temperature=temperature, friction=friction, mass=mass, bounds=bounds,
                                      scheme=scheme))
        if self._device is None:
            raise ValueError("params: no parameters in any group")
        if generator is None:
            generator = torch.Generator(device=self._device)
            generator.manual_seed(int(torch.randint(0, 2**62, ()).item()))
        elif generator.device != self._device:
            raise ValueError(f"generator is on {generator.device}, the params on {self._device}")
        if capturable is None:
            capturable = self._device.type == "cuda" and not fused and noise != "philox"
        self.capturable = capturable
        self._foreach = foreach
        self._fused = self._resolve_fused(fused)
        stream = noise or ("philox" if self._fused else "torch")
        if stream == "philox":
            self._check_philox("noise='philox' asks for the 'philox' noise stream")
        self._noise = NoiseSource(generator, stream)
        self._scratch = Scratch()
        self._spans = FlatSpans()
        self._init_velocity = init_velocity
        self._plan: Plan | None = None
        for group in self.param_groups:
            self._init_velocities(group)

    def _why_not_compiled(self) -> str | None:
        """Why the compiled ops (the fused step, the philox stream) cannot serve these params."""
        odd = {str(p.dtype) for group in self.param_groups for p in group["params"] if p.dtype not in fused_op.DTYPES}
        if self.capturable:
            return "the step is capturable"
        return f"params of dtype {sorted(odd)[0]}" if odd else fused_op.problem(self._device)

    def _resolve_fused(self, wanted: bool | None) -> bool:
        reason = None if wanted is False else self._why_not_compiled()
        if reason is not None and wanted:
            raise ValueError(f"fused=True, but the compiled step cannot run: {reason}")
        return wanted is not False and reason is None

    def _check_philox(self, what: str) -> None:
        """A clear error where the 'philox' noise stream cannot be made."""
        reason = self._why_not_compiled()
        if reason is not None:
            raise ValueError(f"{what}, which needs the compiled kernels ({reason})")

    @property
    def fused(self) -> bool:
        """Whether steps run the compiled one-pass op (`tdlm_lightning.md.fused`)."""
        return self._fused

    @property
    def generator(self) -> torch.Generator:
        """The generator of the velocities, the philox key and the torch stream's noise."""
        return self._noise.generator

    @property
    def noise_stream(self) -> str:
        """The stream of the thermostat's noise: "philox" or "torch"."""
        return self._noise.stream

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Validate and add a group; after construction its velocities are drawn at once."""
        hyper = parse({**self.defaults, **param_group})
        super().add_param_group(param_group)
        group = self.param_groups[-1]
        group["bounds"] = hyper.bounds
        if self._device is None and group["params"]:
            self._device = group["params"][0].device
        bad = [p for p in group["params"] if not p.is_floating_point() or p.device != self._device
               or (self._fused and p.dtype not in fused_op.DTYPES)]
        if bad:
            self.param_groups.pop()
            raise ValueError(f"params must be floating point (float32/64 for the fused step) and all on one device "
                             f"({self._device}; one generator), got {bad[0].dtype} on {bad[0].device}")
        if self._noise is not None:
            self._init_velocities(group)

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

    @torch.no_grad()
    def resample_velocities(self) -> None:
        """Draw fresh Maxwell-Boltzmann velocities with each parameter's CURRENT shape."""
        for group in self.param_groups:
            for p in group["params"]:
                self.state[p]["velocity"] = self._maxwell(p, group)
            pack_velocities(group, self.state)

    @torch.no_grad()
    def step(self, closure: Callable[[], Any] | None = None) -> Any:
        """Advance every parameter with a gradient by one Langevin step of length dt."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        key = layout_key(self.param_groups, self.state)
        if self._plan is None or key is None or self._plan.key != key:
            self._plan = make_plan(self.param_groups, self.state, self._hyper, self._spans, key)
        plan, philox = self._plan, self._noise.philox is not None
        views = iter(self._noise.draw(plan.segments)) if plan.segments and not philox else None
        for call in plan.calls:
            noise = None
            if call.hyper.noise_std > 0:
                noise = self._noise.philox_step(call.firsts) if philox else [next(views) for _ in call.xs]
            functional.step(call.hyper, call.xs, call.grads, call.vs, noise, foreach=self._foreach, fused=self._fused,
                            capturable=self.capturable, scratch=self._scratch)
        if plan.segments and philox:
            self._noise.advance()
        if key is None:
            self._plan = None  # its tensors could change unseen
        return loss

    def capture_key(self) -> tuple | None:
        """What a step captured in a CUDA graph depends on: the tensors' layout and the noise
        buffers' addresses; None when the step is not capturable or its key cannot be formed."""
        key = layout_key(self.param_groups, self.state) if self.capturable else None
        return None if key is None else (key, tuple(b.data_ptr() for b in self._noise.buffers()))

    def kinetic_energy(self) -> Tensor:
        """Sum of m v^2 / 2 over all parameters, a 0-dim tensor on their device (no host sync)."""
        terms = [0.5 * self._hyper(group).mass * self.state[p]["velocity"].square().sum()
                 for group in self.param_groups for p in group["params"]]
        return sum(terms[1:], terms[0])

    def kinetic_temperature(self) -> Tensor:
        """2 KE / (number of degrees of freedom), the instantaneous kinetic kT."""
        dof = sum(self.state[p]["velocity"].numel() for group in self.param_groups for p in group["params"])
        return 2.0 * self.kinetic_energy() / dof

    def state_dict(self) -> dict[str, Any]:
        """The torch optimizer state plus ``generator`` (its state) and, for the philox stream,
        ``noise_stream`` (its key and counter): all an exact resume needs."""
        state = super().state_dict()
        state["generator"] = self.generator.get_state()
        stream = self._noise.stream_state()
        if stream is not None:
            state["noise_stream"] = stream
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore velocities, groups, the generator and the noise stream the state was saved with
        (a state without ``noise_stream`` continues the torch stream)."""
        state_dict = dict(state_dict)
        if "generator" not in state_dict:
            raise ValueError("state_dict has no 'generator' entry: not saved by a LangevinOptimizer")
        generator_state = state_dict.pop("generator")
        stream = state_dict.pop("noise_stream", None)
        philox = None if stream is None else PhiloxStream.from_state(stream)
        if philox is not None:
            self._check_philox("state_dict continues the 'philox' noise stream")
        super().load_state_dict(state_dict)
        for group in self.param_groups:
            pack_velocities(group, self.state)
        self.generator.set_state(generator_state)
        self._noise.philox = philox
        self._plan = None
