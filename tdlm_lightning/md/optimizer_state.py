"""`LangevinOptimizer`'s state beyond torch's (the generator, the noise stream) through every round trip.

torch's `Optimizer.state_dict` holds the velocities and the param groups; the generator's state
and the noise stream (`{"kind": "philox", "key": [k0, k1], "counter": c}` or `{"kind": "torch"}`)
join them in an internal post-hook that runs before any hook a user registers, so those hooks
see them; `load_state_dict` takes them out in an internal pre-hook that runs after the user's
pre-hooks and restores them (with the velocities packed again) before torch runs the post-hooks.
A state saved before its state existed (parameters still on the meta device) holds the seed
instead, and the loading optimizer makes its state again from it. Old states load too: one
without `noise_stream` continues the torch stream. `copy.deepcopy` and pickle carry the flags, the
generator and the stream as well, so a copy continues bit for bit.
"""

from __future__ import annotations

from typing import Any

import torch

from tdlm_lightning.md.flags import counter_on_device
from tdlm_lightning.md.noise import NoiseSource
from tdlm_lightning.md.philox import PhiloxStream
from tdlm_lightning.md.plan import pack_velocities

__all__ = ["StateRoundTrips"]

OWN = "_langevin"  # the pickled state's entry of what torch's __getstate__ leaves out


def _stream_of(entry: Any) -> PhiloxStream | None:
    """The philox stream a state's `noise_stream` entry describes; None for the torch stream."""
    if entry is None or (isinstance(entry, dict) and entry.get("kind") == "torch"):
        return None
    return PhiloxStream.from_state(entry)


class StateRoundTrips:
    """The state_dict hooks and the copy protocol of `LangevinOptimizer` (see the module)."""

    # ---------------------------------------------------------------- hooks, in their order
    def _register_own_hooks(self) -> None:
        post = torch.optim.Optimizer.register_state_dict_post_hook(self, self._add_own_entries)
        pre = torch.optim.Optimizer.register_load_state_dict_pre_hook(self, self._take_own_entries)
        self._own_hooks = (post.id, pre.id)

    def register_state_dict_post_hook(self, hook: Any, prepend: bool = False) -> Any:
        """torch's; the optimizer's own post-hook stays first, so ``hook`` sees the generator and stream."""
        handle = super().register_state_dict_post_hook(hook, prepend)
        self._optimizer_state_dict_post_hooks.move_to_end(self._own_hooks[0], last=False)
        return handle

    def register_load_state_dict_pre_hook(self, hook: Any, prepend: bool = False) -> Any:
        """torch's; the optimizer's own pre-hook stays last, so ``hook`` sees the generator and stream."""
        handle = super().register_load_state_dict_pre_hook(hook, prepend)
        self._optimizer_load_state_dict_pre_hooks.move_to_end(self._own_hooks[1])
        return handle

    def _add_own_entries(self, optimizer: Any, state_dict: dict[str, Any]) -> dict[str, Any]:
        if self._materialize():
            state_dict["generator"] = self._noise.generator.get_state()
            state_dict["noise_stream"] = self._noise.stream_state() or {"kind": "torch"}
        else:  # the state is made from these once the parameters are on a device
            given = self._given_generator
            state_dict["generator"] = None if given is None else given.get_state()
            state_dict["seed"] = self._seed
        return state_dict

    def _take_own_entries(self, optimizer: Any, state_dict: dict[str, Any]) -> dict[str, Any]:
        state_dict = dict(state_dict)
        if "generator" not in state_dict:
            raise ValueError("state_dict has no 'generator' entry: not saved by a LangevinOptimizer")
        generator, stream = state_dict.pop("generator"), state_dict.pop("noise_stream", None)
        if "seed" in state_dict:
            self._loading = ("unmade", state_dict.pop("seed"), generator)
            return state_dict
        philox = _stream_of(stream)
        self._require_state("load_state_dict")
        if philox is not None and self.capturable and not counter_on_device(self._device):
            raise ValueError(f"state_dict continues the 'philox' noise stream, which a capturable step on "
                             f"{self._device.type} cannot take (its counter is a host integer there)")
        self._loading = ("made", generator, philox)
        return state_dict

    def _apply_loaded(self, loading: tuple) -> None:
        """Restore what `_take_own_entries` took, once torch has loaded the velocities and groups."""
        if loading[0] == "unmade":
            _, seed, generator = loading
            self._dematerialize(seed)
            if generator is not None:
                if self._given_generator is None:
                    self._given_generator = torch.Generator(device=self._device or "cpu")
                self._given_generator.set_state(generator)
            self._materialize()
            return
        _, generator, philox = loading
        for i, p in enumerate(p for group in self.param_groups for p in group["params"]):
            if "velocity" not in self.state[p]:
                raise ValueError(f"state_dict has no velocity for parameter {i}: not saved by a LangevinOptimizer "
                                 "over these parameters")
        for group in self.param_groups:
            pack_velocities(group, self.state)
        self._noise.generator.set_state(generator)
        self._noise.restore(philox)
        self._plan = None

    # ------------------------------------------------------------------ copy and pickle
    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        generator = self.generator
        state[OWN] = {
            "flags": self._flags, "init_velocity": self._init_velocity, "seed": self._seed,
            "device": None if self._device is None else str(self._device),
            "generator": None if generator is None else (str(generator.device), generator.get_state()),
            "given": self._given_generator is not None,
            "stream": None if self._noise is None else self._noise.stream_state() or {"kind": "torch"},
            "resolved": (self.capturable, self._fused),
        }
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        own = state.pop(OWN, None)  # present when unpickled or deep-copied, absent inside load_state_dict
        super().__setstate__(state)
        if own is not None:
            self._restore_copy(own)
        loading = self.__dict__.pop("_loading", None)
        if loading is not None:
            self._apply_loaded(loading)

    def _restore_copy(self, own: dict[str, Any]) -> None:
        self._flags, self._init_velocity, self._seed = own["flags"], own["init_velocity"], own["seed"]
        self._device = None if own["device"] is None else torch.device(own["device"])
        generator = None
        if own["generator"] is not None:
            device, generator_state = own["generator"]
            generator = torch.Generator(device=device)
            generator.set_state(generator_state)
        self._given_generator = generator if own["given"] else None
        self.capturable, self._fused = own["resolved"]
        self._noise = None
        if own["stream"] is not None:
            self._noise = NoiseSource(generator, "torch")
            self._noise.restore(_stream_of(own["stream"]))
        self._clear_caches()
        self._register_own_hooks()
