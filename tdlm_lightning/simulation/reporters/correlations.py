"""The correlation functions of Appendix E on a log-spaced clock after each waiting time.

For every reference waiting time (the spawn's `t_w` and any extra `t_w_auto`) a snapshot of S_l
and J_l is taken at t_w (memory O(state) each, never O(trajectory)), and the auto-correlations
c_l(t, t_w), C_l(t, t_w) are measured at t_w + t for t on a log grid up to t* = t_max - t_w.
After the replica spawn the replica correlations q_l, Q_l (pairs a < b within a sample) and the
overlaps of the sign test network's internal representations on the test images (`q_test`,
Fig. 3d) are measured on the spawn's grid, and the full (N_s N_r)^2 overlap matrices of every
layer are kept at the configured times and written to `overlaps.npz`. With the replicas shared
over processes (`simulation.sharding`), every rank keeps the whole run's snapshots and matrices
and rank 0 writes the file:

    t [K], step [K]            time since the spawn's t_w and absolute MD step of each matrix
    sample_of_replica [R]      sample index of every replica (replica-major by sample)
    q [K, L-1, R, R]           q_l^{ab}, hidden layers l = 1..L-1
    Q [K, L, R, R]             Q_l^{ab}, layers l = 1..L
    q_test [K, L-1, R, R]      overlaps of the sign network's hidden spins on the test images
    t_w, n_samples, n_replicas scalars
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from tdlm_lightning.io.atomic import atomic_write
from tdlm_lightning.md.clock import EventClock, log_time_index
from tdlm_lightning.physics.feedforward import forward
from tdlm_lightning.physics.observables import (
    auto_correlation,
    global_average,
    normalised_overlap,
    overlap_matrix,
    sample_of_replica,
    within_sample_pair_mean,
)
from tdlm_lightning.physics.state import REPLICA_DIM, TdlmState
from tdlm_lightning.simulation.reporter import SimulationView
from tdlm_lightning.simulation.reporters.clocked import ClockedReporter, waiting_time_grids
from tdlm_lightning.simulation.reporters.recorder import RunRecorder, elapsed
from tdlm_lightning.simulation.sharding import state_block, whole_state


class CorrelationMonitor(ClockedReporter):
    """Snapshots at each t_w; c, C after every t_w; q, q_normalised, Q, q_test, overlap matrices after the spawn."""

    def __init__(self, recorder: RunRecorder, total_steps: int, points_per_decade: float,
                 waiting: Mapping[float, int], spawn_t_w: float | None = None, overlap_steps: Sequence[int] = (),
                 test_overlaps: bool = True) -> None:
        """`waiting` maps each waiting time to its MD step (`RunSteps.waiting`); `spawn_t_w` is the one
        at which replicas are spawned (None: no replica correlations); `overlap_steps` are the MD
        steps whose overlap matrices are kept."""
        self.grids = waiting_time_grids(total_steps, points_per_decade, waiting)
        super().__init__(EventClock(set().union(*(g.steps for g in self.grids.values()), overlap_steps)))
        self.recorder = recorder
        self.t_w_steps = dict(waiting)
        self.spawn_t_w = spawn_t_w
        self.overlap_steps = set(overlap_steps)
        self.test_overlaps = test_overlaps
        self.snapshots: dict[float, tuple[Tensor, ...]] = {}
        # CPU tensors (not numpy arrays), so checkpoints load with torch.load(weights_only=True).
        self.matrices: dict[str, list[Any]] = {"t": [], "step": [], "q": [], "Q": [], "q_test": []}

    @property
    def replica_pairs(self) -> bool:
        return self.spawn_t_w is not None

    # ----------------------------------------------------------------------- measurements
    @torch.no_grad()
    def measure(self, view: SimulationView) -> None:
        step = view.step
        state = tuple(view.state)
        for t_w, t_w_step in self.t_w_steps.items():
            if step == t_w_step:
                self.snapshots[t_w] = tuple(t.clone() for t in whole_state(view.shards, state))  # of every rank
            if t_w in self.snapshots and step in self.grids[t_w]:
                self._auto_correlations(view, t_w, state)
        if self.replica_pairs and self.spawn_t_w in self.snapshots and step in self.grids[self.spawn_t_w]:
            self._replica_correlations(view, state, keep=step in self.overlap_steps)

    def _layer_values(self, view: SimulationView, quantity: str, t_w: float,
                      per_layer: list[Tensor]) -> None:
        """Rows for layers 1..n and the global average (layer 0) of per-replica values."""
        layers = list(range(len(per_layer) + 1))
        values = torch.stack([global_average(per_layer), *per_layer], dim=1)
        t_w_step = self.t_w_steps[t_w]
        t = elapsed(view, t_w_step)
        tags = {l: f"{quantity}/tw={t_w:g}/{'global' if l == 0 else f'l{l:02d}'}" for l in layers}
        stats = self.recorder.record_replicas(view, quantity, values, layers, tags, t_w=t_w, t_w_step=t_w_step)
        if t > 0:
            for l in layers:
                self.recorder.log_scalar(f"aging_{tags[l]}", stats[0, l], log_time_index(t))

    def _auto_correlations(self, view: SimulationView, t_w: float, state: tuple[Tensor, ...]) -> None:
        reference = self.snapshots[t_w]  # of the whole run
        grow = view.n_total * view.shards.size // reference[1].shape[0]
        if grow > 1:  # a snapshot taken before the spawn serves all replicas of its sample
            reference = tuple(r.repeat_interleave(grow, dim=d) for r, d in zip(reference, REPLICA_DIM.values()))
            self.snapshots[t_w] = reference
        now, then = TdlmState(*state), TdlmState(*state_block(view.shards, reference))
        for quantity, now_layers, then_layers in (("c", now.spin_layers(), then.spin_layers()),
                                                  ("C", now.weight_layers(), then.weight_layers())):
            per_layer = [auto_correlation(x, x0) for x, x0 in zip(now_layers, then_layers)]
            self._layer_values(view, quantity, t_w, per_layer)

    def _replica_correlations(self, view: SimulationView, state: tuple[Tensor, ...], keep: bool) -> None:
        now = TdlmState(*whole_state(view.shards, state))  # pairs of replicas on different ranks meet here
        groups = {"q": now.spin_layers(), "Q": now.weight_layers()}
        if self.test_overlaps:
            groups["q_test"] = forward(now, view.test_images, "sign")[0]
        t = elapsed(view, self.t_w_steps[self.spawn_t_w])
        for quantity, layers in groups.items():
            matrices = torch.stack([overlap_matrix(x) for x in layers])
            self._pair_means(view, quantity, t, matrices)
            if quantity == "q":
                self._pair_means(view, "q_normalised", t, normalised_overlap(matrices))
            if keep:
                self.matrices[quantity].append(matrices.cpu())
        if keep:
            self.matrices["t"].append(t)
            self.matrices["step"].append(view.step)
            self._write_overlaps(view)

    def _pair_means(self, view: SimulationView, quantity: str, t: float, matrices: Tensor) -> None:
        """Rows of the a < b within-sample means of [layers, R, R] overlaps, and their global average."""
        n_s, n_r = view.n_samples, view.n_replicas
        stats = [within_sample_pair_mean(m, n_s, n_r)[:2] for m in (global_average(matrices.movedim(0, -1)),
                                                                      *matrices)]
        stats = torch.tensor([[float(m), float(s)] for m, s in stats])
        for layer, (mean, sem) in enumerate(stats.tolist()):
            tag = f"{quantity}/tw={self.spawn_t_w:g}/{'global' if layer == 0 else f'l{layer:02d}'}"
            self.recorder.record(tag, quantity, layer, self.spawn_t_w, t, view.step, mean, sem, n_s)
            if t > 0:
                self.recorder.log_scalar(f"aging_{tag}", mean, log_time_index(t))

    def _write_overlaps(self, view: SimulationView) -> None:
        if view.shards.rank != 0:
            return
        arrays = {k: torch.stack(v).numpy() if isinstance(v[0], Tensor) else np.asarray(v)
                  for k, v in self.matrices.items() if len(v)}
        arrays.update(sample_of_replica=sample_of_replica(view.n_samples, view.n_replicas).numpy(),
                      t_w=np.float64(self.spawn_t_w), n_samples=np.int64(view.n_samples),
                      n_replicas=np.int64(view.n_replicas))
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **arrays)
        atomic_write(self.recorder.run_dir.overlaps, lambda f: f.write(buffer.getvalue()))

    # --------------------------------------------------------------------- checkpointing
    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "snapshots": self.snapshots, "matrices": self.matrices}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self.snapshots = dict(state_dict["snapshots"])
        self.matrices = {k: list(v) for k, v in state_dict["matrices"].items()}
