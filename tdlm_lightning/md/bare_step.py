"""An optimizer's step without torch.optim's per-call wrapper, where nothing needs the wrapper.

torch.optim wraps every optimizer class's ``step`` in a function that opens a profiler range
(``Optimizer.step#<class>.step``) and runs the registered step hooks. At a small MD state (the
default run's 53,000 degrees of freedom) that wrapper is about a third of the optimizer's
Python per step. `bare_step` returns the wrapped function itself while no step hook is
registered (globally or on the optimizer) and no profiler runs, else ``optimizer.step``, so
hooks and profiles see every step as before.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch.optim import optimizer as torch_optimizer

__all__ = ["bare_step"]


def bare_step(optimizer: Any) -> Callable[[], Any]:
    """``optimizer.step``, or the same step without torch.optim's wrapper where that changes nothing."""
    unwrapped = getattr(type(optimizer).step, "__wrapped__", None)
    hooked = (torch_optimizer._global_optimizer_pre_hooks or torch_optimizer._global_optimizer_post_hooks
              or getattr(optimizer, "_optimizer_step_pre_hooks", None)
              or getattr(optimizer, "_optimizer_step_post_hooks", None))
    if unwrapped is None or hooked or torch.autograd._profiler_enabled():
        return optimizer.step
    return lambda: unwrapped(optimizer)
