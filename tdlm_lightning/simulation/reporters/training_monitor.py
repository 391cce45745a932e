"""Energies, kinetic temperature, accuracies, the spins' mean square and the share of small local
fields on a log-spaced clock from t = 0."""

from __future__ import annotations

import torch

from tdlm_lightning.md.clock import EventClock, log_spaced_steps
from tdlm_lightning.physics.observables import global_average, local_fields, mean_square, small_share
from tdlm_lightning.simulation.reporter import SimulationView
from tdlm_lightning.simulation.reporters.clocked import ClockedReporter
from tdlm_lightning.simulation.reporters.recorder import RunRecorder

SMALL_FIELD = 0.1
"""|h| below it counts as a small local field (quantity "small_fields")."""


class TrainingMonitor(ClockedReporter):
    """Measures E_l(t), E_l(t)/E_l(0) (per layer and total), T_kin beside the bath's kT (the
    temperature schedule's), A(t) of both test networks, the mean square <S_l^2>(t) of every
    hidden layer (quantity "S2", layer 0 = mean over layers) and the share of its local fields
    h_l = J_l S_{l-1} with |h_l| < `SMALL_FIELD` (quantity "small_fields", layer 0 = mean).

    Measurement steps: 0, then `points_per_decade` log-spaced steps per decade up to
    `total_steps`, and that step. Energies come from the forces already computed for the next
    MD step (no extra cost).
    """

    def __init__(self, recorder: RunRecorder, total_steps: int, points_per_decade: float = 10) -> None:
        super().__init__(EventClock(log_spaced_steps(total_steps, points_per_decade)))
        self.recorder = recorder

    @torch.no_grad()
    def measure(self, view: SimulationView) -> None:
        depth = view.settings["depth"]
        layers = list(range(depth + 1))  # 0 = total
        ratio = view.energy_ratio()
        energies = view.energies()
        total = energies.sum(dim=1, keepdim=True)
        total_ratio = total / view.initial_energy.sum(dim=1, keepdim=True)
        rec = self.recorder

        def layer_tags(prefix: str) -> dict[int, str]:
            return {l: f"{prefix}/{'total' if l == 0 else f'l{l:02d}'}" for l in layers}

        rec.record_replicas(view, "energy", torch.cat([total, energies], 1), layers, layer_tags("energy"))
        rec.record_replicas(view, "energy_ratio", torch.cat([total_ratio, ratio], 1), layers,
                            layer_tags("energy_ratio"))
        t = view.time
        kinetic = float(view.kinetic_temperature())
        rec.record("dynamics/kinetic_temperature", "kinetic_temperature", 0, 0.0, t, view.step,
                   kinetic, float("nan"), 1)
        rec.record("dynamics/bath_temperature", "bath_temperature", 0, 0.0, t, view.step,
                   view.bath_temperature(), float("nan"), 1)
        rec.record("dynamics/time", "time", 0, 0.0, t, view.step, t, float("nan"), 1)
        for split in ("test", "train"):
            for activation, acc in view.accuracies(split).items():
                name = f"{split}_accuracy_{activation}"
                rec.record_replicas(view, name, acc.unsqueeze(1), [0], {0: f"accuracy/{split}_{activation}"})
        hidden = list(range(depth))  # 0 = mean over the hidden layers 1..L-1
        state = view.state
        for quantity, per_layer in (("S2", [mean_square(s) for s in state.spin_layers()]),
                                    ("small_fields", [small_share(h, SMALL_FIELD)
                                                      for h in local_fields(state, view.images)])):
            rec.record_replicas(view, quantity, torch.stack([global_average(per_layer), *per_layer], dim=1),
                                hidden, {l: f"{quantity}/{'global' if l == 0 else f'l{l:02d}'}" for l in hidden})
