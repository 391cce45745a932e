"""The thermal deep learning machine as a LightningModule.

Free variables: the hidden spins S_l (one value per training image and neuron, l = 1..L-1) and
the weights J_l (l = 1..L), all in (-1, 1), batched over a leading replica dimension (N_s
independent samples before t_w, N_s * N_r replicas after it, replica-major by sample; layout in
`physics.state`). The training images S_0 and labels S_L are fixed boundaries pulled from the
datamodule.

Each Lightning `training_step` integrates a chunk of MD steps up to the next step some observer
asked to see (or t_max), so the MD step count is exact and Python runs only where something is
observed. `trainer.global_step` counts these chunks; `md_step` counts MD steps and is the x-axis
of every log.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn

from tdlm_lightning.kernels.backend import Backend, resolve
from tdlm_lightning.physics.native_forces import NativeForces
from tdlm_lightning.lightning.cuda_graph import GraphedSteps, StepProgram
from tdlm_lightning.lightning.spin_update import handed_over, step_gradients
from tdlm_lightning.md import LangevinOptimizer, bare_step
from tdlm_lightning.md.clock import md_steps
from tdlm_lightning.md.packing import pack, packed_empty_like, span
from tdlm_lightning.md.schedule import Protocol, TemperatureSchedule
from tdlm_lightning.physics.feedforward import accuracy
from tdlm_lightning.physics.fused_forces import TritonForces
from tdlm_lightning.physics.hamiltonian import AutogradForces, Forces, TorchForces
from tdlm_lightning.physics.state import REPLICA_DIM, TdlmState, uniform_state

__all__ = ["DTYPES", "FORCE_PATHS", "ThermalMachine", "WALLS"]

DTYPES = {"float32": torch.float32, "float64": torch.float64}
FORCE_PATHS = ("analytic", "autograd")
WALLS = (-1.0, 1.0)


class ThermalMachine(L.LightningModule):
    """A TDLM of depth L and width N on M training images, integrated by Langevin MD.

    ``forces`` picks the closed form ("analytic") or the autograd reference; ``backend`` which
    implementation runs the closed form and the update (`kernels.backend`: auto, torch, native, triton).
    ``schedule`` is the heat bath's `md.schedule.Protocol` as a dict (None: kT = ``temperature``).
    """

    def __init__(
        self,
        width: int,
        depth: int,
        n_train: int,
        n_input: int = 784,
        n_output: int = 2,
        n_samples: int = 1,
        dt: float = 1e-2,
        temperature: float = 1e-5,
        friction: float = 1e-3,
        mass: float = 1.0,
        scheme: str = "baoa",
        init_velocity: str = "maxwell",
        forces: str = "analytic",
        backend: str = "auto",
        t_max: float = 1.0,
        dtype: str = "float32",
        seed: int = 0,
        schedule: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        if forces not in FORCE_PATHS:
            raise ValueError(f"forces must be one of {FORCE_PATHS}, got {forces!r}")
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        for key, value, low in (("width", width, 1), ("depth", depth, 2), ("n_train", n_train, 1),
                                ("n_input", n_input, 1), ("n_output", n_output, 1), ("n_samples", n_samples, 1)):
            if int(value) != value or value < low:
                raise ValueError(f"{key} must be an integer >= {low}, got {value}")
        self.save_hyperparameters()
        self.automatic_optimization = False
        self.total_steps = md_steps(t_max, dt, "t_max")
        self.md_step = 0
        self.resumed_at_step = 0  # the checkpoint's MD step when resumed
        self.n_samples = n_samples
        self.n_replicas = 1
        self.interrupt_requested = False  # set by a signal handler: stop at the next MD step
        self.backend_choice: Backend | None = None  # resolved when the boundaries are set
        self.graphed_steps: GraphedSteps | None = None  # replay blocks of steps from a CUDA graph
        self._forces: Forces | None = None
        self._cache: tuple[int, Tensor, TdlmState] | None = None
        self._standalone: LangevinOptimizer | None = None  # the integrator outside a Trainer
        self.protocol = Protocol("quench", temperature, temperature) if schedule is None else Protocol(**schedule)
        self.temperature_schedule: TemperatureSchedule | None = None  # stepped once per MD step

        state = uniform_state(depth, width, n_train, n_input, n_output, n_samples,
                              torch.Generator().manual_seed(seed), DTYPES[dtype])
        for name, tensor in zip(TdlmState._fields, state):
            setattr(self, name, nn.Parameter(tensor))
        self._pack_state()
        self.register_buffer("initial_energy", torch.full((n_samples, depth), math.nan, dtype=DTYPES[dtype]))
        for name in ("images", "labels", "test_images", "test_labels"):
            self.register_buffer(name, None, persistent=False)

    # ----------------------------------------------------------------- state and boundaries
    def _pack_state(self) -> None:
        """Lay S, J_in, J_mid, J_out back to back in one buffer (values kept), so the optimizer
        updates them in one call (`md.packing`), and make the force buffers anew."""
        params = [self.S, self.J_in, self.J_mid, self.J_out]
        if span([p.data for p in params]) is None:
            for p, view in zip(params, pack([p.data for p in params])):
                p.data = view
        self._forces = None
        self._cache = None

    def _apply(self, fn: Any, recurse: bool = True) -> ThermalMachine:
        """Module conversions (`.to(device)`, `.double()`) move each tensor alone: pack them again."""
        module = super()._apply(fn, recurse)
        self._pack_state()
        return module

    @property
    def state(self) -> TdlmState:
        return TdlmState(self.S, self.J_in, self.J_mid, self.J_out)

    @property
    def n_total(self) -> int:
        """Number of replicas currently integrated (N_s before t_w, N_s * N_r after)."""
        return self.J_in.shape[0]

    @property
    def time(self) -> float:
        """MD time t = md_step * dt."""
        return self.md_step * self.hparams.dt

    def spins(self, layer: int) -> Tensor:
        """S_l, [R, N, M], for hidden layer l = 1..L-1."""
        return self.S[layer - 1]

    def weights(self, layer: int) -> Tensor:
        """J_l, [R, N_l, N_{l-1}], for l = 1..L."""
        return self.state.weight_layers()[layer - 1]

    def set_boundaries(self, data: Any) -> None:
        """Take the fixed boundaries S_0, S_L (and the test set) from a `BinaryMnist` or a scenario's
        `Boundaries`, and resolve the backend. Labels are read by argmax unless the data names its
        `readout` (`physics.feedforward.accuracy`)."""
        if data.train_images.shape != (self.hparams.n_train, self.hparams.n_input):
            raise ValueError(
                f"training images have shape {tuple(data.train_images.shape)} but the machine expects "
                f"(n_train, n_input) = ({self.hparams.n_train}, {self.hparams.n_input})"
            )
        real, device = self.S.dtype, self.S.device
        self.images = data.train_images.to(device, real)
        self.labels = data.train_labels.to(device, real)
        self.test_images = data.test_images.to(device, real)
        self.test_labels = data.test_labels.to(device, real)
        self.readout = getattr(data, "readout", "argmax")
        self.backend_choice = resolve(self.hparams.backend, device)
        self._forces = None
        self._cache = None

    def setup(self, stage: str) -> None:
        if self.images is None and self.trainer.datamodule is not None:
            self.trainer.datamodule.setup(stage)
            self.set_boundaries(self.trainer.datamodule.data)

    # ------------------------------------------------------------------------- the physics
    def force_field(self) -> Forces:
        """The forces object of this machine's backend, made anew when the shapes change."""
        if self.images is None:
            raise RuntimeError("the boundaries are not set: call set_boundaries(data) first")
        if self._forces is None:
            state = self.state
            grads = TdlmState(*packed_empty_like(list(state)))  # back to back, as the state
            if self.hparams.forces == "autograd":
                kind = AutogradForces
            elif self.backend_choice.name == "triton" and TritonForces.fits(state):
                kind = TritonForces
            else:
                kind = NativeForces if self.backend_choice.native else TorchForces
            self._forces = kind(state, self.images, self.labels, grads)
        return self._forces

    def forces(self) -> tuple[Tensor, TdlmState]:
        """Per-replica layer energies [R, L] and dH/dx at the current state (cached per step).

        The gradients live in preallocated buffers that the next step's forces overwrite.
        """
        if self._cache is None or self._cache[0] != self.md_step:
            energies, grads = self.force_field()(self.state)
            self._cache = (self.md_step, energies, grads)
        return self._cache[1], self._cache[2]

    def energies(self) -> Tensor:
        """Per-replica layer energies [R, L] at the current step."""
        return self.forces()[0]

    def energy_ratio(self) -> Tensor:
        """E_l(t) / E_l(0) per replica and layer [R, L]; E(0) is recorded at step 0."""
        if torch.isnan(self.initial_energy).all() and self.md_step == 0:
            self.initial_energy.copy_(self.energies())
        return self.energies() / self.initial_energy

    def invalidate_forces(self) -> None:
        """Forget cached forces after the state was changed outside the integrator."""
        self._cache = None

    def accuracies(self, split: str = "test") -> dict[str, Tensor]:
        """Per-replica accuracy [R] of the sign and tanh feed-forward networks on a split."""
        images, labels = (self.test_images, self.test_labels) if split == "test" else (self.images, self.labels)
        return {act: accuracy(self.state, images, labels, act, self.readout) for act in ("sign", "tanh")}

    def force_paths(self) -> dict[str, str]:
        """What a trajectory's round-off depends on, as run.json and the checkpoint record it."""
        forces = self.force_field()
        return {"backend": self.backend_choice.name, "forces": type(forces).__name__,
                "first_layer_path": getattr(forces, "first_layer_path", "GEMMs")}

    # ------------------------------------------------------------------------- integration
    def make_optimizer(self, **options: Any) -> LangevinOptimizer:
        """The Langevin integrator of this machine's dynamics; ``options`` go to LangevinOptimizer
        (e.g. ``capturable=True``). The update is the compiled one where the backend is native or triton."""
        if "fused" not in options and self.backend_choice is not None:
            choice = self.backend_choice  # the triton step is capturable, the native one is not:
            options["fused"] = choice.fused and (choice.name == "triton" or not options.get("capturable"))
        hp = self.hparams
        return LangevinOptimizer(
            self.parameters(), dt=hp.dt, temperature=self.protocol.temperature(0), friction=hp.friction, mass=hp.mass,
            bounds=WALLS, scheme=hp.scheme, init_velocity=hp.init_velocity, **options,
        )

    def make_schedule(self, optimizer: LangevinOptimizer) -> TemperatureSchedule | None:
        """The heat bath's schedule on ``optimizer`` from this MD step on; None where kT is constant."""
        return None if self.protocol.constant else TemperatureSchedule(optimizer, self.protocol, self.md_step - 1)

    def configure_optimizers(self) -> LangevinOptimizer | dict[str, Any]:
        """The integrator, and its temperature schedule in Lightning's scheduler slot (checkpointed
        with the run; this machine steps it after every MD step)."""
        optimizer = self.make_optimizer()
        self.temperature_schedule = self.make_schedule(optimizer)
        if self.temperature_schedule is None:
            return optimizer
        return {"optimizer": optimizer, "lr_scheduler": self.temperature_schedule}

    @property
    def integrator(self) -> LangevinOptimizer:
        """The optimizer that integrates this machine: the Trainer's, or the one `integrate` was given."""
        if self._trainer is not None and self.trainer.optimizers:
            return self.trainer.optimizers[0]
        if self._standalone is None:
            raise RuntimeError("no integrator yet: run under a Trainer or call integrate(n, optimizer)")
        return self._standalone

    def kinetic_temperature(self) -> Tensor:
        """The instantaneous kinetic kT of all degrees of freedom, of every rank's replicas (a 0-dim tensor)."""
        kinetic = self.integrator.kinetic_temperature()  # ranks hold equal blocks: their mean is the whole run's
        return kinetic if self._trainer is None else self.trainer.strategy.reduce(kinetic, reduce_op="mean")

    def bath_temperature(self) -> float:
        """The heat bath's kT of the next MD step (the schedule's value)."""
        return self.integrator.param_groups[0]["temperature"]

    def _set_grads(self, grads: TdlmState) -> None:
        """dH/dx as the parameters' .grad (persistent buffers, usually in place; None freezes one)."""
        for p, g in zip((self.S, self.J_in, self.J_mid, self.J_out), grads):
            if p.grad is not g:
                p.grad = g

    def _step(self, optimizer: Any, forces: Any) -> None:
        """One MD step: the forces, then the update (the spins' fused into the forces' pass, `spin_update`)."""
        self._set_grads(step_gradients(self.force_field(), optimizer, self.state, WALLS, forces))
        bare_step(optimizer)()

    def _run_steps(self, n_steps: int, optimizer: torch.optim.Optimizer) -> None:
        """n_steps MD steps with no bookkeeping (what a CUDA graph captures)."""
        for _ in range(n_steps):
            self._step(optimizer, lambda: self.force_field()(self.state))

    def _eager_step(self, optimizer: Any) -> None:
        """One MD step (from the cached forces unless fused: observers usually computed them)."""
        self._step(optimizer, self.forces)
        self.md_step += 1
        if self.temperature_schedule is not None:
            self.temperature_schedule.step()

    @torch.no_grad()
    def integrate(self, n_steps: int, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Advance exactly n_steps MD steps (forces at the end are cached for observers).

        Inside Lightning the last step of the chunk goes through the LightningOptimizer wrapper,
        so `trainer.global_step` counts chunks; the others call the raw optimizer directly, since
        the wrapper's Python costs as much as a small step. With `graphed_steps` set, whole blocks
        of steps that fit before the chunk's last step are replayed from a CUDA graph. A signal
        (`interrupt_requested`) ends the chunk early at a step (or block) boundary.
        """
        wrapped = self.optimizers() if optimizer is None else None
        raw = optimizer if optimizer is not None else wrapped.optimizer
        if optimizer is not None and optimizer is not self._standalone:
            self._standalone = optimizer
            self.temperature_schedule = self.make_schedule(optimizer)
        left = n_steps
        while left and not self.interrupt_requested:
            graphed = self.graphed_steps is not None and self.temperature_schedule is None  # a graph holds kT fixed
            program = self._graph_program(raw) if graphed else None
            block = self.graphed_steps.block(program.key) if program is not None else 0
            if 0 < block <= left - (wrapped is not None):
                self.graphed_steps.advance(program)
                self.md_step += block
                self.invalidate_forces()
            else:
                block = 1
                self._eager_step(wrapped if (wrapped is not None and left == 1) else raw)
            left -= block
        self.forces()

    def _graph_program(self, optimizer: torch.optim.Optimizer) -> StepProgram:
        """This machine's steps as a `StepProgram` for `GraphedSteps`."""
        forces = self.force_field()
        self._set_grads(handed_over(forces, optimizer, self.S, WALLS))  # the layout the key then records
        key = getattr(optimizer, "capture_key", lambda: None)()
        params = list(self.parameters())
        stream = getattr(optimizer, "philox_state", None)  # the counter a captured step advances on the device
        tensors = [p.data for p in params] + [optimizer.state[p]["velocity"] for p in params]
        return StepProgram(run=lambda n: self._run_steps(n, optimizer),
                           tensors=tensors if stream is None else [*tensors, stream],
                           generator=optimizer.generator,
                           key=None if key is None else (key, id(forces)))

    def next_event_step(self) -> int:
        """The next MD step any observer (a callback with `next_md_step`) or t_max asks for."""
        candidates = [self.total_steps]
        for callback in self.trainer.callbacks if self._trainer is not None else []:
            ask = getattr(callback, "next_md_step", None)
            if ask is not None and (step := ask(self.md_step)) is not None:
                candidates.append(step)
        return max(self.md_step, min(candidates))

    def training_step(self, batch: Any, batch_idx: int) -> None:
        self.integrate(self.next_event_step() - self.md_step)
        if self.md_step >= self.total_steps:
            self.trainer.should_stop = True

    # --------------------------------------------------------------------------- replicas
    def spawn_replicas(self, n_replicas: int, resample_velocities: bool = True) -> None:
        """Copy each of the N_s samples into n_replicas replicas with the same positions.

        Parameters keep their identity (their .data grows along the replica dimension), so the
        optimizer and its param_groups stay valid; with ``resample_velocities`` the integrator
        then draws fresh Maxwell-Boltzmann velocities for every replica.
        """
        if self.n_replicas != 1:
            raise RuntimeError("replicas were already spawned")
        for name, dim in REPLICA_DIM.items():
            p = getattr(self, name)
            p.data = p.data.repeat_interleave(n_replicas, dim=dim)
            p.grad = None
        self._pack_state()
        self.initial_energy = self.initial_energy.repeat_interleave(n_replicas, dim=0)
        self.n_replicas = n_replicas
        if resample_velocities:
            self.integrator.resample_velocities()

    # ------------------------------------------------------------------------- checkpoints
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["tdlm"] = {"md_step": self.md_step, "n_replicas": self.n_replicas, **self.force_paths()}

    def check_settings(self, checkpoint: dict[str, Any]) -> None:
        """Refuse a checkpoint made with other settings: only t_max and the backend may change."""
        saved = checkpoint.get("hyper_parameters", {})
        free = ("t_max", "backend")  # a backend change is warned about on load (round-off, not physics)
        changed = sorted(k for k in self.hparams if k not in free and saved.get(k) != self.hparams[k])
        if changed:
            detail = ", ".join(f"{k}: checkpoint {saved.get(k)!r} vs config {self.hparams[k]!r}" for k in changed)
            raise ValueError(f"the checkpoint was made with other settings ({detail}); only t_max and the backend "
                             "may change when resuming")

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.check_settings(checkpoint)
        meta = checkpoint["tdlm"]
        self.md_step = self.resumed_at_step = meta["md_step"]
        if meta["n_replicas"] != self.n_replicas:
            # Grow to the checkpoint's replica layout before its tensors (and velocities) are copied in.
            self.spawn_replicas(meta["n_replicas"], resample_velocities=False)
        saved_spins = checkpoint.get("state_dict", {}).get("S")
        if saved_spins is not None and saved_spins.shape != self.S.shape:
            raise ValueError(f"the checkpoint's spins S have shape {list(saved_spins.shape)}, this machine's "
                             f"{list(self.S.shape)} ([L-1, R, N, M], neuron-major); a checkpoint of another layout "
                             "cannot be continued")
        for key, path in self.force_paths().items():
            saved_path = meta.get(key)
            if saved_path is not None and saved_path != path:
                warnings.warn(f"the checkpoint was integrated with {key} {saved_path!r} and this run uses {path!r} "
                              "(another machine.backend, a CPU where the kernels do not build, or another version "
                              "of this code): it continues the same dynamics with other float round-off, not bit "
                              "for bit", UserWarning, stacklevel=2)
        self.invalidate_forces()
