"""A thermal deep learning machine integrated by Langevin MD, in plain Python.

Free variables: the hidden spins S_l (one value per training image and neuron, l = 1..L-1) and
the weights J_l (l = 1..L), all in (-1, 1), batched over a leading replica dimension (N_s
independent samples before t_w, N_s * N_r replicas after it, replica-major by sample; layout in
`physics.state`). The training images S_0 and labels S_L are fixed boundaries (`set_boundaries`).

`run_to(step, reporters)` integrates in chunks up to the next step a reporter asks to see
(`simulation.reporter`), so the MD step count is exact and Python runs only where something is
observed. A Lightning run drives the same object (`lightning.machine`).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable, Mapping
from types import MappingProxyType
from typing import Any

import torch
from torch import Tensor

from tdlm_lightning.kernels.backend import Backend, resolve
from tdlm_lightning.md import LangevinOptimizer, bare_step
from tdlm_lightning.md.clock import md_steps
from tdlm_lightning.md.packing import packed_empty_like
from tdlm_lightning.md.plan import pack_velocities
from tdlm_lightning.md.schedule import Protocol, TemperatureSchedule
from tdlm_lightning.physics.feedforward import accuracy
from tdlm_lightning.physics.fused_forces import TritonForces
from tdlm_lightning.physics.hamiltonian import AutogradForces, Forces, TorchForces
from tdlm_lightning.physics.native_forces import NativeForces
from tdlm_lightning.physics.state import DTYPES, REPLICA_DIM, TdlmState, uniform_state
from tdlm_lightning.simulation.cuda_graph import GraphedSteps, StepProgram
from tdlm_lightning.simulation.reporter import Reporter, SimulationView
from tdlm_lightning.simulation.sharding import Shards
from tdlm_lightning.simulation.spin_update import handed_over, step_gradients
from tdlm_lightning.simulation.tensors import TdlmTensors

__all__ = ["Simulation", "VELOCITIES", "WALLS"]

WALLS = (-1.0, 1.0)
VELOCITIES = ("maxwell", "inherit")
"""The replicas' velocities at a spawn: fresh Maxwell-Boltzmann at kT, or their sample's."""
FREE_SETTINGS = ("t_max", "backend")
"""The settings a resumed run may change (a backend change is warned about: round-off, not physics)."""


class Simulation:
    """A TDLM of depth L and width N on M training images, integrated by Langevin MD.

    ``forces`` picks the closed form ("analytic") or the autograd reference; ``backend`` which
    implementation runs the closed form and the update (`kernels.backend`: auto, torch, native, triton).
    ``schedule`` is the heat bath's `md.schedule.Protocol` as a dict (None: kT = ``temperature``).
    """

    def __init__(self, width: int, depth: int, n_train: int, n_input: int = 784, n_output: int = 2,
                 n_samples: int = 1, dt: float = 1e-2, temperature: float = 1e-5, friction: float = 1e-3,
                 mass: float = 1.0, scheme: str = "baoa", init_velocity: str = "maxwell", forces: str = "analytic",
                 backend: str = "auto", t_max: float = 1.0, dtype: str = "float32", seed: int = 0,
                 schedule: dict[str, Any] | None = None) -> None:
        self._settings = dict(width=width, depth=depth, n_train=n_train, n_input=n_input, n_output=n_output,
                              n_samples=n_samples, dt=dt, temperature=temperature, friction=friction, mass=mass,
                              scheme=scheme, init_velocity=init_velocity, forces=forces, backend=backend,
                              t_max=t_max, dtype=dtype, seed=seed, schedule=schedule)
        self.total_steps = md_steps(t_max, dt, "t_max")
        self.md_step = 0
        self.resumed_at_step = 0  # the checkpoint's MD step when resumed
        self.n_samples = n_samples
        self.n_replicas = 1
        self.shards = Shards()  # the processes sharing the replicas (`simulation.sharding`)
        self.protocol = Protocol("quench", temperature, temperature) if schedule is None else Protocol(**schedule)
        self.backend_choice: Backend | None = None  # resolved when the boundaries are set
        self.graphed_steps: GraphedSteps | None = None  # replay blocks of steps from a CUDA graph
        self.optimizer: LangevinOptimizer | None = None  # made by `make_optimizer`
        self.schedule: TemperatureSchedule | None = None  # stepped once per MD step
        self.boundaries: Any = None  # the data `set_boundaries` was given
        self.readout = "argmax"
        self.tensors = TdlmTensors(uniform_state(depth, width, n_train, n_input, n_output, n_samples,
                                                 torch.Generator().manual_seed(seed), DTYPES[dtype]))
        self._forces: tuple[int, Forces] | None = None  # with the tensors' layout it was made for
        self._cache: tuple[int, Tensor, TdlmState] | None = None
        self._interrupted = False
        self.view = SimulationView(self)

    # ----------------------------------------------------------------- state and boundaries
    @property
    def settings(self) -> Mapping[str, Any]:
        """The constructor's arguments (what a checkpoint must agree with)."""
        return MappingProxyType(self._settings)

    @property
    def state(self) -> TdlmState:
        return self.tensors.state

    @property
    def n_total(self) -> int:
        """Number of replicas currently integrated (N_s before t_w, N_s * N_r after)."""
        return self.tensors.J_in.shape[0]

    @property
    def time(self) -> float:
        """MD time t = md_step * dt."""
        return self.md_step * self._settings["dt"]

    def to(self, *args: Any, **kwargs: Any) -> Simulation:
        """Move or convert the state and the boundaries as `nn.Module.to` does (then make the optimizer)."""
        self.tensors.to(*args, **kwargs)
        return self

    def set_boundaries(self, data: Any) -> None:
        """Take the fixed boundaries S_0, S_L (and the test set) from a `BinaryMnist` or a scenario's
        `Boundaries`, and resolve the backend. Labels are read by argmax unless the data names its
        `readout` (`physics.feedforward.accuracy`)."""
        expected = (self._settings["n_train"], self._settings["n_input"])
        if data.train_images.shape != expected:
            raise ValueError(f"training images have shape {tuple(data.train_images.shape)} but the simulation "
                             f"expects (n_train, n_input) = {expected}")
        t = self.tensors
        real, device = t.S.dtype, t.S.device
        t.images, t.labels = data.train_images.to(device, real), data.train_labels.to(device, real)
        t.test_images, t.test_labels = data.test_images.to(device, real), data.test_labels.to(device, real)
        self.readout = getattr(data, "readout", "argmax")
        self.boundaries = data
        self.backend_choice = resolve(self._settings["backend"], device)
        self._forces = self._cache = None

    # ------------------------------------------------------------------------- the physics
    def force_field(self) -> Forces:
        """The forces object of this simulation's backend, made anew when the tensors' layout changes."""
        t = self.tensors
        if t.images is None:
            raise RuntimeError("the boundaries are not set: call set_boundaries(data) first")
        if self._forces is None or self._forces[0] != t.layout:
            state = self.state
            grads = TdlmState(*packed_empty_like(list(state)))  # back to back, as the state
            if self._settings["forces"] == "autograd":
                kind = AutogradForces
            elif self.backend_choice.name == "triton" and TritonForces.fits(state):
                kind = TritonForces
            else:
                kind = NativeForces if self.backend_choice.native else TorchForces
            self._forces = (t.layout, kind(state, t.images, t.labels, grads))
            self._cache = None
        return self._forces[1]

    def forces(self) -> tuple[Tensor, TdlmState]:
        """Per-replica layer energies [R, L] and dH/dx at the current state (cached per step).

        The gradients live in preallocated buffers that the next step's forces overwrite.
        """
        field = self.force_field()
        if self._cache is None or self._cache[0] != self.md_step:
            energies, grads = field(self.state)
            self._cache = (self.md_step, energies, grads)
        return self._cache[1], self._cache[2]

    def energies(self) -> Tensor:
        """Per-replica layer energies [R, L] at the current step."""
        return self.forces()[0]

    def start(self) -> None:
        """Make the integrator if there is none yet and take E(0) at t = 0 (once: a resumed state
        has it); call when the state is on its device."""
        if self.optimizer is None:
            self.make_optimizer()
        if self.md_step == 0 and torch.isnan(self.tensors.initial_energy).all():
            self.tensors.initial_energy.copy_(self.energies())

    def energy_ratio(self) -> Tensor:
        """E_l(t) / E_l(0) per replica and layer [R, L]."""
        return self.energies() / self.tensors.initial_energy

    def invalidate_forces(self) -> None:
        """Forget cached forces after the state was changed outside the integrator."""
        self._cache = None

    def accuracies(self, split: str = "test") -> dict[str, Tensor]:
        """Per-replica accuracy [R] of the sign and tanh feed-forward networks on a split."""
        t = self.tensors
        images, labels = (t.test_images, t.test_labels) if split == "test" else (t.images, t.labels)
        return {act: accuracy(self.state, images, labels, act, self.readout) for act in ("sign", "tanh")}

    def force_paths(self) -> dict[str, str]:
        """What a trajectory's round-off depends on, as run.json and the checkpoint record it."""
        forces = self.force_field()
        return {"backend": self.backend_choice.name, "forces": type(forces).__name__,
                "first_layer_path": getattr(forces, "first_layer_path", "GEMMs")}

    # ------------------------------------------------------------------------- integration
    def make_optimizer(self, **options: Any) -> LangevinOptimizer:
        """Make the Langevin integrator of this simulation's dynamics, and the temperature schedule
        on it from this MD step on; ``options`` go to LangevinOptimizer (e.g. ``capturable=True``).
        The update is the compiled one where the backend is native or triton."""
        if "fused" not in options and self.backend_choice is not None:
            choice = self.backend_choice  # the triton step is capturable, the native one is not:
            options["fused"] = choice.fused and (choice.name == "triton" or not options.get("capturable"))
        hp = self._settings
        self.optimizer = LangevinOptimizer(
            self.tensors.parameters(), dt=hp["dt"], temperature=self.protocol.temperature(0), friction=hp["friction"],
            mass=hp["mass"], bounds=WALLS, scheme=hp["scheme"], init_velocity=hp["init_velocity"], **options,
        )
        self.schedule = None if self.protocol.constant else TemperatureSchedule(self.optimizer, self.protocol,
                                                                                  self.md_step - 1)
        return self.optimizer

    def velocities(self) -> TdlmState:
        """The velocities of S, J_in, J_mid, J_out (the optimizer's state)."""
        return TdlmState(*(self.optimizer.state[p]["velocity"] for p in self.state))

    def kinetic_temperature(self) -> Tensor:
        """The instantaneous kinetic kT of all degrees of freedom, of every rank's replicas (a 0-dim tensor)."""
        return self.shards.mean(self.optimizer.kinetic_temperature())  # ranks hold equal blocks

    def bath_temperature(self) -> float:
        """The heat bath's kT of the next MD step (the schedule's value)."""
        return self.optimizer.param_groups[0]["temperature"]

    def interrupt(self) -> None:
        """End the integration under way at the next step (or block) boundary (a signal handler's
        call); `advance` stops at every call until `run_to` has ended on it."""
        self._interrupted = True

    def _set_grads(self, grads: TdlmState) -> None:
        """dH/dx as the parameters' .grad (persistent buffers, usually in place; None freezes one)."""
        for p, g in zip(self.state, grads):
            if p.grad is not g:
                p.grad = g

    def _step(self, optimizer: Any, forces: Callable[[], tuple[Tensor, TdlmState]]) -> None:
        """One MD step: the forces, then the update (the spins' fused into the forces' pass, `spin_update`)."""
        self._set_grads(step_gradients(self.force_field(), optimizer, self.state, WALLS, forces))
        bare_step(optimizer)()

    def _run_steps(self, n_steps: int) -> None:
        """n_steps MD steps with no bookkeeping (what a CUDA graph captures)."""
        for _ in range(n_steps):
            self._step(self.optimizer, lambda: self.force_field()(self.state))

    def _eager_step(self, optimizer: Any) -> None:
        """One MD step (from the cached forces unless fused: reporters usually computed them)."""
        self._step(optimizer, self.forces)
        self.md_step += 1
        if self.schedule is not None:
            self.schedule.step()

    @torch.no_grad()
    def advance(self, n_steps: int, last_update: Any = None) -> None:
        """Advance exactly n_steps MD steps (forces at the end are cached for reporters).

        ``last_update`` takes the last step's update instead of the optimizer (a Lightning run's
        wrapper of it, which counts the chunk); the other steps call the optimizer directly. With
        `graphed_steps` set, whole blocks of steps that fit before that step are replayed from a
        CUDA graph. `interrupt()` ends it early at a step (or block) boundary.
        """
        self.start()
        left = n_steps
        while left and not self._interrupted:
            graphed = self.graphed_steps is not None and self.schedule is None  # a graph holds kT fixed
            program = self.step_program() if graphed else None
            block = self.graphed_steps.block(program.key) if program is not None else 0
            if 0 < block <= left - (last_update is not None):
                self.graphed_steps.advance(program)
                self.md_step += block
                self.invalidate_forces()
            else:
                block = 1
                self._eager_step(last_update if (last_update is not None and left == 1) else self.optimizer)
            left -= block
        self.forces()

    def step_program(self) -> StepProgram:
        """This simulation's steps as a `StepProgram` for `GraphedSteps`."""
        optimizer, forces = self.optimizer, self.force_field()
        self._set_grads(handed_over(forces, optimizer, self.tensors.S, WALLS))  # the layout the key then records
        key = optimizer.capture_key()
        stream = optimizer.philox_state  # the counter a captured step advances on the device
        tensors = [*(p.data for p in self.state), *self.velocities()]
        return StepProgram(run=self._run_steps, tensors=tensors if stream is None else [*tensors, stream],
                           generator=optimizer.generator, key=None if key is None else (key, id(forces)))

    def next_stop(self, reporters: Iterable[Reporter], until: int | None = None) -> int:
        """The next MD step any reporter asks to see, or ``until`` (default t_max), whichever is first."""
        candidates = [self.total_steps if until is None else until]
        candidates += [step for r in reporters if (step := r.next_step(self.md_step)) is not None]
        return max(self.md_step, min(candidates))

    def report(self, reporters: Iterable[Reporter]) -> None:
        """Show the current state to every reporter, in order."""
        for reporter in reporters:
            reporter.report(self.view)

    def run_to(self, step: int | None = None, reporters: Iterable[Reporter] = ()) -> None:
        """Integrate to MD step ``step`` (default t_max), reporting here and wherever a reporter asks;
        an `interrupt()` ends it at the next stop (reported), and the next call goes on from there."""
        reporters = list(reporters)
        step = self.total_steps if step is None else step
        self.start()
        self.report(reporters)
        while self.md_step < step and not self._interrupted:
            self.advance(self.next_stop(reporters, step) - self.md_step)
            self.report(reporters)
        self._interrupted = False

    # --------------------------------------------------------------------------- replicas
    def spawn_replicas(self, n_replicas: int, velocities: str = "maxwell") -> None:
        """Copy each of the N_s samples into n_replicas replicas with the same positions.

        The Parameters keep their identity, so the optimizer stays valid. Their velocities are
        fresh Maxwell-Boltzmann at the bath's kT from the optimizer's generator (``"maxwell"``),
        or their sample's (``"inherit"``), so that they differ only by the noise each replica
        draws from then on.
        """
        if velocities not in VELOCITIES:
            raise ValueError(f"velocities must be one of {VELOCITIES}, got {velocities!r}")
        parents = [v.clone() for v in self.velocities()] if velocities == "inherit" else None
        self._grow(n_replicas)
        if parents is None:
            self.optimizer.resample_velocities()
            return
        for p, velocity, dim in zip(self.state, parents, REPLICA_DIM.values()):
            self.optimizer.state[p]["velocity"] = velocity.repeat_interleave(n_replicas, dim=dim)
        for group in self.optimizer.param_groups:
            pack_velocities(group, self.optimizer.state)

    def _grow(self, n_replicas: int) -> None:
        if self.n_replicas != 1:
            raise RuntimeError("replicas were already spawned")
        self.tensors.repeat_replicas(n_replicas)
        self.n_replicas = n_replicas

    # ------------------------------------------------------------------------- checkpoints
    def record(self) -> dict[str, Any]:
        """The step, the replica layout and the force paths (a checkpoint's "tdlm" entry)."""
        return {"md_step": self.md_step, "n_replicas": self.n_replicas, **self.force_paths()}

    def check_settings(self, saved: Mapping[str, Any]) -> None:
        """Refuse the settings of another run: only t_max and the backend may change."""
        changed = sorted(k for k in self._settings if k not in FREE_SETTINGS and saved.get(k) != self._settings[k])
        if changed:
            detail = ", ".join(f"{k}: checkpoint {saved.get(k)!r} vs config {self._settings[k]!r}" for k in changed)
            raise ValueError(f"the checkpoint was made with other settings ({detail}); only t_max and the backend "
                             "may change when resuming")

    def restore(self, record: Mapping[str, Any], tensors: Mapping[str, Tensor]) -> None:
        """Take a checkpoint's step and replica layout (`record`) before its ``tensors`` are loaded."""
        self.md_step = self.resumed_at_step = record["md_step"]
        if record["n_replicas"] != self.n_replicas:
            self._grow(record["n_replicas"])  # the velocities come with the optimizer's state
        saved_spins = tensors.get("S")
        if saved_spins is not None and saved_spins.shape != self.tensors.S.shape:
            raise ValueError(f"the checkpoint's spins S have shape {list(saved_spins.shape)}, this simulation's "
                             f"{list(self.tensors.S.shape)} ([L-1, R, N, M], neuron-major); a checkpoint of another "
                             "layout cannot be continued")
        for key, path in self.force_paths().items():
            saved_path = record.get(key)
            if saved_path is not None and saved_path != path:
                warnings.warn(f"the checkpoint was integrated with {key} {saved_path!r} and this run uses {path!r} "
                              "(another machine.backend, a CPU where the kernels do not build, or another version "
                              "of this code): it continues the same dynamics with other float round-off, not bit "
                              "for bit", UserWarning, stacklevel=3)
        self.invalidate_forces()

    def state_dict(self) -> dict[str, Any]:
        """Everything a run continues from bit for bit, in a checkpoint's layout."""
        return {"hyper_parameters": dict(self._settings), "tdlm": self.record(), "state_dict": self.tensors.state_dict(),
                "optimizer_states": [self.optimizer.state_dict()],
                "lr_schedulers": [] if self.schedule is None else [self.schedule.state_dict()]}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        """Continue from `state_dict()`'s dict (boundaries set first); refuses other settings."""
        self.check_settings(state_dict["hyper_parameters"])
        self.restore(state_dict["tdlm"], state_dict["state_dict"])
        self.tensors.load_state_dict(state_dict["state_dict"])
        self.make_optimizer().load_state_dict(state_dict["optimizer_states"][0])
        if self.schedule is not None:
            self.schedule.load_state_dict(state_dict["lr_schedulers"][0])
