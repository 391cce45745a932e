"""Shared fixtures: small random TDLM states; the Triton tests' rerun in the interpreter."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tdlm_lightning.kernels import build, triton_support
from tdlm_lightning.physics.state import TdlmState

# The suite's tensors are small: one intra-op thread keeps their many tiny ops from
# oversubscribing the cores that the test processes and the sweeps they start share.
torch.set_num_threads(1)


def _native_problem() -> str | None:
    try:
        build.load()
    except build.KernelBuildError as error:
        return str(error)
    return None


NATIVE_PROBLEM = _native_problem()
needs_native = pytest.mark.skipif(NATIVE_PROBLEM is not None, reason=f"native kernels unavailable: {NATIVE_PROBLEM}")
"""Tests of the compiled CPU kernels: skipped (with the reason) where they do not build."""


HAS_TRITON = importlib.util.find_spec("triton") is not None
TRITON_DEVICE = "cpu" if triton_support.interpreted() else "cuda"
"""Where the Triton kernels run in this process: CPU tensors under TRITON_INTERPRET=1, else CUDA."""
needs_triton = pytest.mark.skipif(not (HAS_TRITON and (triton_support.interpreted() or torch.cuda.is_available())),
                                  reason="runs under TRITON_INTERPRET=1 (the file's rerun in the interpreter)")
"""Tests of Triton kernels: they run in the interpreter's rerun of their file, or on a CUDA device."""
reruns_in_interpreter = pytest.mark.skipif(not HAS_TRITON or triton_support.interpreted(),
                                           reason="triton is not installed, or this is the run in the interpreter")


def rerun_in_interpreter(test_file: str) -> None:
    """Run ``test_file`` again in a subprocess with TRITON_INTERPRET=1, which must be set before the
    kernels are first imported, and assert that its tests pass there."""
    env = {**os.environ, "TRITON_INTERPRET": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-m", "pytest", "-o", "addopts=", "-q", "-p", "no:cacheprovider", "-rs",
                           "-W", "ignore::RuntimeWarning", test_file],
                          cwd=Path(test_file).parent, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0 and " passed" in done.stdout, done.stdout[-4000:] + done.stderr[-2000:]


def run_langevin(opt, x: torch.Tensor, dudx, steps: int) -> None:
    """`steps` optimizer steps of a single tensor x in the potential whose gradient is dudx."""
    for _ in range(steps):
        x.grad = dudx(x.detach())
        opt.step()


def random_state(depth: int, replicas: int, n_train: int, width: int, n_input: int, dtype=torch.float64,
                 seed: int = 0) -> tuple[TdlmState, torch.Tensor, torch.Tensor]:
    """A uniform random state in (-1, 1) (layout of `physics.state`) with +/-1 images and one-hot +/-1 labels."""
    g = torch.Generator().manual_seed(seed)

    def u(*shape):
        return torch.rand(*shape, generator=g, dtype=dtype) * 2 - 1

    state = TdlmState(u(depth - 1, replicas, width, n_train), u(replicas, width, n_input),
                      u(depth - 2, replicas, width, width), u(replicas, 2, width))
    images = torch.where(u(n_train, n_input) > 0, 1.0, -1.0).to(dtype)
    labels = torch.eye(2, dtype=dtype)[torch.randint(0, 2, (n_train,), generator=g)] * 2 - 1
    return state, images, labels


@pytest.fixture
def make_state():
    return random_state


# No replicas unless a test asks for them (replicas.n_replicas, replicas.t_w).
TINY = ["data.n_train=20", "data.n_test=20", "machine.width=4", "machine.depth=4", "replicas.n_samples=2",
        "replicas.n_replicas=1", "replicas.t_w=null", "t_max=1.0", "observe.points_per_decade=4",
        "trainer.enable_progress_bar=false", "logger.tensorboard=false"]


def compose(overrides: list[str]):
    """The project's Hydra config with overrides, as train.py would see it."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from tdlm_lightning.train import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return hydra_compose(config_name="config", overrides=overrides)


@pytest.fixture
def tiny_config():
    """A composed config for a seconds-long run; extra overrides are appended."""
    return lambda *extra: compose(TINY + list(extra))
