"""Stop a run whose physics went wrong, before it writes more wrong numbers.

Checked at every stop of the simulation, the state it starts from included (so at least every
checkpoint interval):
- every energy and every state tensor must be finite (else: stop at once);
- the kinetic temperature must stay inside [kinetic_temperature_min, kinetic_temperature_max]
  for no longer than `window` MD time. The default upper bound is 10x the temperature the
  system would have if its whole initial energy E(0) + K(0) were turned into heat,
  2 (E(0) + K(0)) / n_dof + T, with T the temperature schedule's highest kT: friction only
  removes energy and the bath adds ~kT per degree of freedom, so a correct trajectory never
  gets there; a dt that is too large does.
The guard raises `DivergenceError` naming the step, the layer and the likely cause. It is listed
before the checkpoint, so the last good checkpoint is never overwritten by a bad state.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from tdlm_lightning.physics.state import REPLICA_DIM, TdlmState
from tdlm_lightning.simulation.reporter import SimulationView
from tdlm_lightning.simulation.sharding import whole_replicas

HEADROOM = 10.0


class DivergenceError(RuntimeError):
    """The trajectory became non-finite or left the allowed kinetic-temperature band."""


def _per_layer(tensor: torch.Tensor, name: str) -> torch.Tensor:
    """[n_layers, rest] of a state tensor: layer-major tensors (replica dim 1) split by layer."""
    return tensor.flatten(1) if REPLICA_DIM[name] == 1 else tensor.reshape(1, -1)


def _layer_names(depth: int) -> dict[str, list[str]]:
    return {"S": [f"S_{l}" for l in range(1, depth)], "J_in": ["J_1"],
            "J_mid": [f"J_{l}" for l in range(2, depth)], "J_out": [f"J_{depth}"]}


class DivergenceGuard:
    """Non-finite state or energy: stop now; kinetic temperature out of band too long: stop."""

    def __init__(self, kinetic_temperature_max: float | None = None, kinetic_temperature_min: float = 0.0,
                 window: float = 0.0) -> None:
        self.kinetic_temperature_max = kinetic_temperature_max
        self.kinetic_temperature_min = kinetic_temperature_min
        self.window = window
        self.out_of_band_since: float | None = None

    def _upper_bound(self, view: SimulationView) -> float:
        if self.kinetic_temperature_max is not None:
            return self.kinetic_temperature_max
        n_dof = sum(p.numel() for p in view.state) / view.n_total
        initial = float(whole_replicas(view.shards, view.initial_energy).sum(dim=1).mean())
        temperature = view.protocol.highest  # the hottest bath of the temperature schedule
        return HEADROOM * (2 * initial / n_dof + 2 * temperature)

    def next_step(self, step: int) -> None:
        return None  # it checks wherever the simulation stops

    def report(self, view: SimulationView) -> None:
        step, names = view.step, _layer_names(view.settings["depth"])
        energies = whole_replicas(view.shards, view.energies())  # every rank decides alike, so all stop together
        bad = (~torch.isfinite(energies)).any(dim=0)
        if bad.any():
            layers = ", ".join(f"E_{int(l) + 1}" for l in bad.nonzero().flatten())
            raise DivergenceError(f"MD step {step}: energies not finite in layers {layers} (likely cause: non-finite "
                                  "forces from a dt too large or a corrupted state)")
        state = view.state
        for name, layers in names.items():
            tensor = getattr(state, name)
            per_layer = whole_replicas(view.shards, _per_layer(tensor.isfinite(), name).all(dim=-1)[None]).all(dim=0)
            if not per_layer.all():
                which = layers[int((~per_layer).nonzero()[0])] if len(layers) > 1 else layers[0]
                raise DivergenceError(f"MD step {step}: {which} has non-finite entries (likely cause: dt too large)")
        self._check_temperature(view, names)

    def _check_temperature(self, view: SimulationView, names: dict[str, list[str]]) -> None:
        kinetic = float(view.kinetic_temperature())
        low, high = self.kinetic_temperature_min, self._upper_bound(view)
        if low <= kinetic <= high and math.isfinite(kinetic):
            self.out_of_band_since = None
            return
        if self.out_of_band_since is None:
            self.out_of_band_since = view.time
        if view.time - self.out_of_band_since >= self.window:
            hottest, value = self._hottest_layer(view, names)
            cause = "dt too large for the forces" if kinetic > high else "the heat bath or friction is misconfigured"
            raise DivergenceError(
                f"MD step {view.step}: kinetic temperature {kinetic:.4g} outside [{low:.4g}, {high:.4g}] since "
                f"t = {self.out_of_band_since:g} (window {self.window:g}); hottest layer {hottest} at {value:.4g}; "
                f"likely cause: {cause}")

    @staticmethod
    def _hottest_layer(view: SimulationView, names: dict[str, list[str]]) -> tuple[str, float]:
        best = ("?", -math.inf)
        mass = view.settings["mass"]
        velocities: TdlmState = view.velocities()
        for name, layers in names.items():
            per_layer = _per_layer(getattr(velocities, name).square(), name).mean(dim=-1) * mass
            per_layer = whole_replicas(view.shards, per_layer[None]).mean(dim=0)  # equal blocks: the whole run's mean
            for label, value in zip(layers, per_layer.tolist()):
                if value > best[1]:
                    best = (label, value)
        return best

    def state_dict(self) -> dict[str, Any]:
        return {"out_of_band_since": self.out_of_band_since}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.out_of_band_since = state_dict["out_of_band_since"]
