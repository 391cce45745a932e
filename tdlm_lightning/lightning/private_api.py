"""The parts of Lightning that are not its public API, which `lightning.strategy` needs.

A run shared by K processes under Hydra must start its children as the current Hydra job (in
its output directory), not as the command line Lightning re-runs, which in a sweep is the whole
sweep. Lightning has no public way to change the children's command: its launcher for that is
`_SubprocessScriptLauncher` (its hook `_call_children_scripts`, its `procs`), the command it
builds `_basic_subprocess_cmd`, and a strategy picks its launcher in `_configure_launcher`.
They are named here alone; `tests/test_strategy.py` fails when Lightning changes them.
"""

from lightning.fabric.strategies.launchers.subprocess_script import _basic_subprocess_cmd
from lightning.pytorch.strategies.launchers.subprocess_script import _SubprocessScriptLauncher

__all__ = ["LAUNCHER_HOOKS", "STRATEGY_HOOKS", "SubprocessScriptLauncher", "basic_subprocess_cmd"]

SubprocessScriptLauncher = _SubprocessScriptLauncher
basic_subprocess_cmd = _basic_subprocess_cmd
LAUNCHER_HOOKS = ("_call_children_scripts", "_check_can_spawn_children")
"""The launcher's methods `strategy.JobLauncher` overrides or calls."""
STRATEGY_HOOKS = ("_configure_launcher",)
"""The strategy's method `strategy.ReplicaShards` overrides to pick its launcher."""
