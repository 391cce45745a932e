"""machine.backend: what each choice resolves to, and why."""

from __future__ import annotations

import pytest
import torch

from conftest import needs_native
from tdlm_lightning.kernels import backend, build


def test_torch_is_taken_as_asked():
    choice = backend.resolve("torch", "cpu")
    assert (choice.name, choice.reason, choice.native) == ("torch", "requested", False)


@needs_native
def test_auto_picks_the_native_kernels_on_a_cpu_where_they_build():
    choice = backend.resolve("auto", "cpu")
    assert choice.native and choice.reason.startswith("auto:") and build.cpu_description() in choice.reason


def test_a_failed_build_falls_back_under_auto_and_is_an_error_under_native(monkeypatch):
    def failing() -> None:
        raise build.KernelBuildError("the native kernels did not build or load: no compiler")

    monkeypatch.setattr(build, "load", failing)
    choice = backend.resolve("auto", "cpu")
    assert choice.name == "torch" and "no compiler" in choice.reason
    with pytest.raises(build.KernelBuildError, match="machine.backend=native: .*no compiler"):
        backend.resolve("native", "cpu")


def test_native_is_refused_off_the_cpu_and_auto_says_why():
    with pytest.raises(ValueError, match="machine.backend=native runs on CPU only"):
        backend.resolve("native", torch.device("meta"))
    choice = backend.resolve("auto", torch.device("meta"))
    assert choice.name == "torch" and "CPU code" in choice.reason


def test_an_unknown_backend_names_the_key():
    with pytest.raises(ValueError, match="machine.backend must be one of"):
        backend.resolve("fast", "cpu")
