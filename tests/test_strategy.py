"""The parts of Lightning that are not its public API and that `lightning.strategy` relies on
(`lightning.private_api` names them): these tests fail when Lightning changes them."""

from __future__ import annotations

import inspect
import sys

from lightning.fabric.plugins.environments import LightningEnvironment
from lightning.pytorch.strategies import DDPStrategy, Strategy

from tdlm_lightning.lightning import private_api
from tdlm_lightning.lightning.strategy import JobLauncher, ReplicaShards


def test_the_launcher_still_starts_its_children_through_the_hook_the_job_launcher_overrides():
    launcher = private_api.SubprocessScriptLauncher
    for hook in private_api.LAUNCHER_HOOKS:
        assert callable(getattr(launcher, hook, None)), hook
    assert "self._call_children_scripts()" in inspect.getsource(launcher.launch)
    made = JobLauncher(LightningEnvironment(), 2, 1)
    assert (made.cluster_environment.__class__, made.num_processes, made.num_nodes, made.procs) == \
        (LightningEnvironment, 2, 1, [])


def test_the_children_command_is_still_this_interpreter_running_this_script():
    command = list(private_api.basic_subprocess_cmd())  # the interpreter, the script (or -m module), its arguments
    arguments = sys.argv[1:]
    assert command[0] == sys.executable and command[len(command) - len(arguments):] == arguments


def test_a_strategy_still_picks_its_launcher_in_the_hook_replica_shards_overrides():
    for hook in private_api.STRATEGY_HOOKS:
        assert hook in vars(DDPStrategy) and hook in vars(ReplicaShards), hook
    assert "_launcher" in inspect.getsource(Strategy.launcher.fget)
