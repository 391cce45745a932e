"""Temperature protocols: their values, their validation, the bath they give a LangevinOptimizer
step by step, their config keys, their log, and an exact resume of a run under one."""

from __future__ import annotations

import math

import pandas as pd
import pytest
import torch

from conftest import TINY, compose
from test_sweeps import QUICK_MAX_STEPS, _compose, _sweep_points
from tdlm_lightning.config import ConfigError
from tdlm_lightning.md import LangevinOptimizer, Protocol, TemperatureSchedule
from tdlm_lightning.md.schedule import KINDS
from tdlm_lightning.run import build_run, execute, prepare_config


def test_each_kind_takes_its_values():
    hot, cold = 1e-2, 1e-4
    quench = Protocol("quench", hot, cold, start=3)
    assert [quench.temperature(n) for n in (0, 2, 3, 9)] == [hot, hot, cold, cold]
    assert Protocol("quench", hot, cold).constant  # start = 0: the bath is at T_end from the first step
    linear = Protocol("linear", hot, cold, start=10, end=30)
    assert linear.temperature(0) == linear.temperature(10) == hot and linear.temperature(30) == cold
    assert linear.temperature(20) == pytest.approx((hot + cold) / 2, rel=1e-12)
    exponential = Protocol("exponential", hot, cold, start=10, end=30)
    assert exponential.temperature(20) == pytest.approx(math.sqrt(hot * cold), rel=1e-12)
    assert exponential.temperature(15) == pytest.approx(hot * (cold / hot) ** 0.25, rel=1e-12)
    stepped = Protocol("stepped", hot, cold, start=10, end=30, jumps=2)
    levels = [stepped.temperature(n) for n in (10, 19, 20, 29, 30, 99)]
    assert levels == pytest.approx([hot, hot, 1e-3, 1e-3, cold, cold], rel=1e-12)
    assert stepped.temperature(20) == exponential.temperature(20)  # the staircase meets the ramp at its jumps
    assert not stepped.constant and stepped.highest == hot


@pytest.mark.parametrize("fields,message", [
    (dict(kind="cooling"), "kind must be one of"),
    (dict(T_start=-1.0), "T_start must be >= 0"),
    (dict(kind="exponential", T_end=0.0), "T_end must be > 0"),
    (dict(end=5), "end must be > start=5"),
    (dict(jumps=0), "jumps must be an integer >= 1"),
    (dict(start=1.5), "start must be an integer"),
    (dict(T_end=math.inf), "T_end must be a finite real number"),
], ids=lambda v: str(v) if isinstance(v, dict) else None)
def test_a_bad_protocol_is_refused_naming_the_field(fields, message):
    args = dict(kind="linear", T_start=1e-2, T_end=1e-4, start=5, end=50, jumps=1) | fields
    with pytest.raises(ValueError, match=message):
        Protocol(**args)


def free_particles(n: int, temperature: float) -> tuple[torch.Tensor, LangevinOptimizer]:
    """n free particles (zero force) with a strong thermostat: a = exp(-friction dt), a^2 = 1/e."""
    x = torch.zeros(n, dtype=torch.float64, requires_grad=True)
    x.grad = torch.zeros_like(x)
    return x, LangevinOptimizer([x], dt=0.01, temperature=temperature, friction=50.0,
                                generator=torch.Generator().manual_seed(1))


@pytest.mark.parametrize("kind", ["quench", "linear", "exponential", "stepped"])
def test_the_bath_of_each_step_is_the_protocols_value(kind):
    """For free particles the baoa thermostat maps m<v^2> exactly: u' = a^2 u + (1 - a^2) kT_n, so
    the measured kinetic temperature after every step must follow that recursion with kT_n =
    protocol(n); kT applied one step late or early would miss it by ~(1 - a^2) x the jump."""
    protocol = Protocol(kind, 1.0, 0.05, start=4, end=24 if kind != "quench" else 4, jumps=4)
    n = 20_000
    x, optimizer = free_particles(n, protocol.temperature(0))
    schedule = TemperatureSchedule(optimizer, protocol)
    a2 = math.exp(-2 * 50.0 * 0.01)
    expected = protocol.temperature(0)
    for step in range(32):
        optimizer.step()
        schedule.step()
        expected = a2 * expected + (1 - a2) * protocol.temperature(step)
        measured = float(optimizer.kinetic_temperature())
        # The mean of n squared Gaussians has relative sd sqrt(2/n) = 1%; 5 sd bounds 32 correlated
        # draws with a failure chance below 1e-5.
        assert measured == pytest.approx(expected, rel=5 * math.sqrt(2 / n)), step
        assert optimizer.param_groups[0]["temperature"] == protocol.temperature(step + 1)


def test_the_schedule_sets_every_group_and_reloads_its_step():
    a, b = (torch.zeros(3, requires_grad=True) for _ in range(2))
    protocol = Protocol("linear", 1.0, 0.0, start=0, end=10)
    optimizer = LangevinOptimizer([{"params": [a]}, {"params": [b], "friction": 2.0}], dt=0.1, temperature=1.0,
                                  friction=1.0)
    schedule = TemperatureSchedule(optimizer, protocol)
    for _ in range(4):
        schedule.step()
    assert [g["temperature"] for g in optimizer.param_groups] == [protocol.temperature(4)] * 2
    assert schedule.get_last_temperature() == protocol.temperature(4)
    fresh = TemperatureSchedule(optimizer, protocol)
    assert optimizer.param_groups[0]["temperature"] == 1.0
    fresh.load_state_dict(schedule.state_dict())
    assert fresh.last_step == 4 and optimizer.param_groups[1]["temperature"] == protocol.temperature(4)
    other = TemperatureSchedule(optimizer, Protocol("linear", 2.0, 0.0, start=0, end=10))
    with pytest.raises(ValueError, match="saved with protocol"):
        other.load_state_dict(schedule.state_dict())


@pytest.mark.parametrize("overrides,key", [
    (["dynamics.schedule.kind=linear"], "dynamics.schedule.T_start"),  # nothing to anneal from
    (["dynamics.schedule.kind=exponential", "dynamics.schedule.T_start=0"], "dynamics.schedule.T_start"),
    (["dynamics.schedule.kind=stepped", "dynamics.schedule.T_start=1e-3", "dynamics.temperature=0"],
     "dynamics.temperature"),
    (["dynamics.schedule.kind=linear", "dynamics.schedule.T_start=1e-3", "dynamics.schedule.t_end=9"],
     "dynamics.schedule.t_end"),  # beyond t_max
    (["dynamics.schedule.kind=linear", "dynamics.schedule.T_start=1e-3", "dynamics.schedule.t_start=0.005"],
     "dynamics.schedule.t_start"),  # half a step
    (["dynamics.schedule.kind=stepped", "dynamics.schedule.T_start=1e-3", "dynamics.schedule.jumps=0"],
     "dynamics.schedule.jumps"),
    (["dynamics.schedule.kind=annealing"], "dynamics.schedule.kind"),
], ids=lambda v: v[-1] if isinstance(v, list) else None)
def test_a_bad_schedule_names_its_key(overrides, key, tmp_path):
    with pytest.raises(ConfigError) as error:
        build_run(compose(TINY + overrides), tmp_path / "run")
    assert error.value.key == key and not (tmp_path / "run").exists()


class Stopped(RuntimeError):
    """The run was ended on purpose, as by a kill."""


class StopAtStep:
    """A reporter that ends the chunk at MD step `step` and raises there, after the others saw it."""

    def __init__(self, step: int) -> None:
        self.step = step

    def next_step(self, step: int) -> int | None:
        return self.step if step < self.step else None

    def report(self, view) -> None:
        if view.step >= self.step:
            raise Stopped(f"stopped at MD step {self.step}")


# Annealing from kT = 1e-2 to 1e-4 between t = 0.2 and 1.2 of t_max = 1.5 (150 steps); checkpoints
# every 40 steps, so a stop at step 70 resumes from step 40, inside the ramp.
SCHEDULED = TINY + ["t_max=1.5", "dynamics.temperature=1e-4", "dynamics.schedule.kind=exponential",
                    "dynamics.schedule.T_start=1e-2", "dynamics.schedule.t_start=0.2",
                    "dynamics.schedule.t_end=1.2", "checkpoint.every_steps=40"]


def test_a_scheduled_run_logs_its_bath_and_resumes_bit_for_bit(tmp_path):
    reference = build_run(compose(SCHEDULED), tmp_path / "reference")
    execute(reference)
    protocol = reference.steps.protocol
    frame = pd.read_csv(tmp_path / "reference" / "metrics.csv")
    bath = frame[frame.quantity == "bath_temperature"]
    assert len(bath) > 5 and bath["mean"].tolist() == [protocol.temperature(int(s)) for s in bath.step]
    assert not frame[frame.quantity == "kinetic_temperature"].empty  # logged beside it

    stopped = build_run(compose(SCHEDULED + ["ckpt_path=last"]), tmp_path / "resumed")
    stopped.machine.reporters.append(StopAtStep(70))
    with pytest.raises(Stopped):
        execute(stopped)
    checkpoint = torch.load(tmp_path / "resumed" / "checkpoints" / "last.ckpt", weights_only=False)
    assert checkpoint["tdlm"]["md_step"] == 40 and checkpoint["lr_schedulers"][0]["last_step"] == 40
    execute(build_run(compose(SCHEDULED + ["ckpt_path=last"]), tmp_path / "resumed"))
    a, b = (tmp_path / name for name in ("reference", "resumed"))
    assert (a / "metrics.csv").read_bytes() == (b / "metrics.csv").read_bytes()
    ca, cb = (torch.load(d / "checkpoints" / "last.ckpt", weights_only=False) for d in (a, b))
    assert ca["lr_schedulers"] == cb["lr_schedulers"]
    for key, value in ca["state_dict"].items():
        assert torch.equal(value, cb["state_dict"][key]), key
    for p, q in zip(ca["optimizer_states"][0]["state"].values(), cb["optimizer_states"][0]["state"].values()):
        assert torch.equal(p["velocity"], q["velocity"])

    other = SCHEDULED + ["dynamics.schedule.T_start=2e-2", f"ckpt_path={b / 'checkpoints' / 'last.ckpt'}"]
    with pytest.raises(ValueError, match="schedule: checkpoint"):
        execute(build_run(compose(other), tmp_path / "changed"))


def test_the_protocols_preset_sweeps_every_kind_into_one_bath():
    points = _sweep_points(_compose(["experiment=temperature_protocols_quick"]))
    protocols = {}
    for point in points:
        cfg = _compose(["experiment=temperature_protocols_quick", *point])
        protocol = prepare_config(cfg).steps.protocol
        protocols[protocol.kind] = protocol
        assert cfg.dynamics.friction == 1e-2 and cfg.t_max / cfg.dynamics.dt <= QUICK_MAX_STEPS  # as quick_base
    assert sorted(protocols) == sorted(KINDS)
    assert {p.T_end for p in protocols.values()} == {1e-5}
    assert protocols["quench"].constant and all(p.T_start == 1e-2 for k, p in protocols.items() if k != "quench")
