"""The thermal deep learning machine as a LightningModule.

Free variables: the hidden spins S_l (one value per training image and neuron, l = 1..L-1) and
the weights J_l (l = 1..L), all in (-1, 1), batched over a leading replica dimension (N_s
independent samples before t_w, N_s * N_r replicas after it, replica-major by sample). The
training images S_0 and labels S_L are fixed boundaries pulled from the datamodule.

Each Lightning `training_step` integrates a chunk of MD steps up to the next step some observer
asked to see (or t_max), so the MD step count is exact and Python runs only where something is
observed. `trainer.global_step` counts these chunks; `md_step` counts MD steps and is the x-axis
of every log.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn

from tdlm_lightning import faults, native
from tdlm_lightning.cuda_graph import GraphedSteps
from tdlm_lightning.feedforward import accuracy
from tdlm_lightning.hamiltonian import FORCE_PATHS, ForceBuffers, TdlmState
from tdlm_lightning.optim import LangevinOptimizer
from tdlm_lightning.optim.packing import pack, span

DTYPES = {"float32": torch.float32, "float64": torch.float64}
# Replica dimension of each state tensor (S and J_mid are layer-major).
REPLICA_DIM = {"S": 1, "J_in": 0, "J_mid": 1, "J_out": 0}
WALLS = (-1.0, 1.0)


def md_steps(t: float, dt: float, key: str = "t") -> int:
    """The number of MD steps in MD time t; t must be a whole number of steps."""
    steps = round(t / dt)
    if steps < 0 or not math.isclose(steps * dt, t, rel_tol=1e-9, abs_tol=1e-12):
        raise ValueError(f"{key}={t} is not a non-negative whole number of steps of dt={dt}")
    return steps


@contextmanager
def cores_for_the_step(optimizer: torch.optim.Optimizer, kernels_carry_the_step: bool) -> Iterator[None]:
    """Share the cores between torch's intra-op threads and the compiled kernels while a block of
    steps runs. Torch's OpenMP threads spin for a while after each parallel operation, so the
    threads a compiled kernel starts then find their cores taken (at the issue's size on two
    cores a step without a noise worker took 8.7 ms with torch on both threads, 5.4 ms with torch
    on one); and a noise worker (`LangevinOptimizer.prefetches_noise`) holds a core of its own.
    So torch runs on one thread where the compiled kernels carry the step
    (`ThermalMachine.kernels_carry_the_step`), on one thread less beside a noise worker, and as
    it was otherwise; the compiled kernels get the rest (`native.lend_threads`), so they keep all
    the threads. No result depends on a thread count (docs/performance.md, "Threads")."""
    threads = torch.get_num_threads()
    if kernels_carry_the_step:
        torch_threads = 1
    elif getattr(optimizer, "prefetches_noise", False):
        torch_threads = max(1, threads - 1)
    else:
        torch_threads = threads
    if torch_threads == threads:
        yield
        return
    torch.set_num_threads(torch_threads)
    try:
        with native.lend_threads(threads - torch_threads):
            yield
    finally:
        torch.set_num_threads(threads)


class ThermalMachine(L.LightningModule):
    """A TDLM of depth L and width N on M training images, integrated by Langevin MD."""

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
        t_max: float = 1.0,
        dtype: str = "float32",
        seed: int = 0,
    ) -> None:
        super().__init__()
        if forces not in FORCE_PATHS:
            raise ValueError(f"forces must be one of {sorted(FORCE_PATHS)}, got {forces!r}")
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        for key, value, low in (("width", width, 1), ("depth", depth, 2), ("n_train", n_train, 1),
                                ("n_input", n_input, 1), ("n_output", n_output, 2), ("n_samples", n_samples, 1)):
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
        self._force_fn = FORCE_PATHS[forces]
        self._cache: tuple[int, Tensor, TdlmState] | None = None
        self._force_buffers: ForceBuffers | None = None
        self.graphed_steps: GraphedSteps | None = None  # replay blocks of steps from a CUDA graph

        generator = torch.Generator().manual_seed(seed)
        real = DTYPES[dtype]

        def uniform(*shape: int) -> nn.Parameter:
            return nn.Parameter(torch.rand(*shape, generator=generator, dtype=real) * 2 - 1)

        R, M, N = n_samples, n_train, width
        self.S = uniform(depth - 1, R, M, N)
        self.J_in = uniform(R, N, n_input)
        self.J_mid = uniform(depth - 2, R, N, N)
        self.J_out = uniform(R, n_output, N)
        self._pack_state()
        self.register_buffer("initial_energy", torch.full((R, depth), math.nan, dtype=real))
        for name in ("images", "labels", "test_images", "test_labels"):
            self.register_buffer(name, None, persistent=False)

    # ----------------------------------------------------------------- state and boundaries
    def _pack_state(self) -> None:
        """Lay S, J_in, J_mid, J_out back to back in one buffer (values kept), so the optimizer
        updates them with one kernel per operation (`optim.packing`)."""
        params = [self.S, self.J_in, self.J_mid, self.J_out]
        if span([p.data for p in params]) is None:
            for p, view in zip(params, pack([p.data for p in params])):
                p.data = view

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

    def elapsed(self, t_w: float) -> float:
        """MD time since t_w, counted in whole steps (so equal for every t_w at equal step gaps)."""
        return (self.md_step - md_steps(t_w, self.hparams.dt, "t_w")) * self.hparams.dt

    def spins(self, layer: int) -> Tensor:
        """S_l, [R, M, N], for hidden layer l = 1..L-1."""
        return self.S[layer - 1]

    def weights(self, layer: int) -> Tensor:
        """J_l, [R, N_l, N_{l-1}], for l = 1..L."""
        if layer == 1:
            return self.J_in
        if layer == self.hparams.depth:
            return self.J_out
        return self.J_mid[layer - 2]

    def set_boundaries(self, data: Any) -> None:
        """Take the fixed boundaries S_0, S_L (and the test set) from a `BinaryMnist`."""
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
        self._cache = None

    def setup(self, stage: str) -> None:
        if self.images is None and self.trainer.datamodule is not None:
            self.trainer.datamodule.setup(stage)
            self.set_boundaries(self.trainer.datamodule.data)

    # ------------------------------------------------------------------------- the physics
    def forces(self) -> tuple[Tensor, TdlmState]:
        """Per-replica layer energies [R, L] and dH/dx at the current state (cached per step).

        The gradients live in preallocated buffers that the next step's forces overwrite.
        """
        if self._cache is None or self._cache[0] != self.md_step:
            state = self.state
            energies, grads = self._force_fn(state, self.images, self.labels, out=self._force_workspace(state))
            self._cache = (self.md_step, energies, grads)
        return self._cache[1], self._cache[2]

    def _force_workspace(self, state: TdlmState) -> ForceBuffers:
        """The preallocated force buffers, made anew when the shapes change (a replica spawn)."""
        if self._force_buffers is None or not self._force_buffers.fits(state, self.images, self.labels):
            self._force_buffers = ForceBuffers(state, self.images, self.labels)
        return self._force_buffers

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
        return {act: accuracy(self.state, images, labels, act) for act in ("sign", "tanh")}

    def make_optimizer(self, **options: Any) -> LangevinOptimizer:
        """The Langevin integrator of this machine's dynamics; `options` go to LangevinOptimizer
        (e.g. ``capturable=True``). Where the compiled kernels carry the step, ``prefetch_noise``
        defaults to off: the fused update then makes the noise on all the kernels' threads, which
        is faster than a worker thread competing for the same cores (5.4 against 5.9 ms a step at
        the issue's size) and holds no noise buffer (a state's worth of memory)."""
        hp = self.hparams
        if options.get("prefetch_noise") is None and self._compiled_forces() and not options.get("capturable") \
                and options.get("fused_step") is not False and options.get("noise") in (None, "philox"):
            options["prefetch_noise"] = False
        return LangevinOptimizer(
            self.parameters(), dt=hp.dt, temperature=hp.temperature, friction=hp.friction, mass=hp.mass,
            bounds=WALLS, scheme=hp.scheme, init_velocity=hp.init_velocity, **options,
        )

    def configure_optimizers(self) -> LangevinOptimizer:
        return self.make_optimizer()

    @torch.no_grad()
    def integrate(self, n_steps: int, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Advance exactly n_steps MD steps (forces at the end are cached for observers).

        Inside Lightning the last step of the chunk goes through the LightningOptimizer wrapper,
        so `trainer.global_step` counts chunks; the others call the raw optimizer directly,
        since the wrapper costs ~50 us per call. With `graphed_steps` set, whole blocks of steps
        that fit before the chunk's last step are replayed from a CUDA graph. A signal
        (`interrupt_requested`) ends the chunk early at a step (or block) boundary.
        """
        wrapped = self.optimizers() if optimizer is None else None
        raw = optimizer if optimizer is not None else wrapped.optimizer
        with cores_for_the_step(raw, self.kernels_carry_the_step(raw)):
            left = n_steps
            while left and not self.interrupt_requested:
                block, key = self._graph_block(raw, left - (wrapped is not None))
                if block:
                    self.graphed_steps.advance(self, raw, key)
                else:
                    block = 1
                    self._eager_steps(1, wrapped if (wrapped is not None and left == 1) else raw)
                left -= block

    def _eager_steps(self, n_steps: int, optimizer: Any) -> None:
        """n_steps plain MD steps, leaving the forces at the final state cached."""
        params = (self.S, self.J_in, self.J_mid, self.J_out)
        for _ in range(n_steps):
            if self.md_step == faults.KILL_AT_STEP:
                faults.die()
            for p, g in zip(params, self.forces()[1]):
                if p.grad is not g:  # the force buffers persist: usually already in place
                    p.grad = g
            optimizer.step()
            self.md_step += 1
        self.forces()

    def _graph_key(self, optimizer: torch.optim.Optimizer) -> tuple | None:
        """What a captured block depends on: the optimizer's tensors and groups, and the force buffers."""
        key = getattr(optimizer, "capture_key", lambda: None)()
        buffers = self._force_buffers
        return None if key is None or buffers is None else (key, id(buffers), buffers.key)

    def _graph_block(self, optimizer: torch.optim.Optimizer, room: int) -> tuple[int, tuple | None]:
        """The steps the next graph block takes when one fits in `room` steps (and no fault is due
        in it), else 0; and the graph key it was asked for."""
        if self.graphed_steps is None:
            return 0, None
        self.forces()  # the force buffers are part of the key
        key = self._graph_key(optimizer)
        block = self.graphed_steps.block(key)
        due = faults.KILL_AT_STEP is not None and self.md_step <= faults.KILL_AT_STEP < self.md_step + block
        return (block if 0 < block <= room and not due else 0), key

    def _restore_bookkeeping(self, md_step: int, forces: tuple[Tensor, TdlmState]) -> None:
        """Set the MD step and the forces cached for it (after a graph replay or capture)."""
        self.md_step = md_step
        self._cache = (md_step, *forces)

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
    def spawn_replicas(self, n_replicas: int) -> None:
        """Copy each of the N_s samples into n_replicas replicas with the same positions.

        Parameters keep their identity (their .data grows along the replica dimension), so the
        optimizer and its param_groups stay valid; the caller then draws fresh velocities.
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
        self.invalidate_forces()

    def first_layer_path(self) -> str:
        """How this machine computes the first layer's products (`ForceBuffers.first_layer_path`):
        one of the two choices of kernels that change the roundings, so a run's trajectory depends on it."""
        return self._force_workspace(self.state).first_layer_path

    def _compiled_forces(self) -> bool:
        """Whether the analytic forces run their products in the compiled kernels: the first
        layer's gathers and the upper layers' pass (False before the boundaries are set)."""
        if self.hparams.forces != "analytic" or self.images is None:
            return False
        buffers = self._force_workspace(self.state)
        return buffers.marked is not None and buffers.upper is not None

    def kernels_carry_the_step(self, optimizer: torch.optim.Optimizer) -> bool:
        """Whether a step of ``optimizer`` leaves torch only light work: the forces' products are
        compiled (`_compiled_forces`) and so is the update (`LangevinOptimizer.uses_fused_step`)."""
        return bool(getattr(optimizer, "uses_fused_step", False)) and self._compiled_forces()

    def upper_layers_path(self) -> str:
        """How this machine computes the rest of the forces, layer 1 from its tanh on and layers 2..L
        (`ForceBuffers.upper_layers_path`): the other such choice."""
        return self._force_workspace(self.state).upper_layers_path

    def force_paths(self) -> dict[str, str]:
        """Both choices by name, as run.json and the checkpoint record them."""
        return {"first_layer_path": self.first_layer_path(), "upper_layers_path": self.upper_layers_path()}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["tdlm"] = {"md_step": self.md_step, "n_replicas": self.n_replicas, **self.force_paths()}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        saved = checkpoint.get("hyper_parameters", {})
        changed = sorted(k for k in self.hparams if k != "t_max" and saved.get(k) != self.hparams[k])
        if changed:
            detail = ", ".join(f"{k}: checkpoint {saved.get(k)!r} vs config {self.hparams[k]!r}" for k in changed)
            raise ValueError(f"the checkpoint was made with other settings ({detail}); only t_max may change "
                             "when resuming")
        meta = checkpoint["tdlm"]
        self.md_step = self.resumed_at_step = meta["md_step"]
        if meta["n_replicas"] != self.n_replicas:
            # Grow to the checkpoint's replica layout before its tensors are copied in.
            self.spawn_replicas(meta["n_replicas"])
        parts = ("the first layer's products", "the rest of the forces")
        for (key, path), what in zip(self.force_paths().items(), parts):
            saved_path = meta.get(key)
            if saved_path is not None and saved_path != path:
                warnings.warn(f"the checkpoint was integrated with {saved_path} for {what} and this run uses {path} "
                              "(compiled kernels unavailable, TDLM_NATIVE set differently or another version of "
                              "this code): it continues the same dynamics with other float round-off, not bit for "
                              "bit", UserWarning, stacklevel=2)
        self.invalidate_forces()
