"""Statistical suite for LangevinOptimizer: correlations, Boltzmann sampling, groups, dtypes,
validation, and use inside a plain Lightning training loop.

Each statistical test uses many independent walkers in one tensor; tolerances are derived in
comments from the number of effectively independent samples. Fixed seeds make the tests
deterministic; the stated significance is what the test would have for a fresh seed.
"""

from __future__ import annotations

import math

import lightning as L
import numpy as np
import pytest
import torch
from scipy import integrate, stats

from conftest import run_langevin as _run

from tdlm_lightning.md import LangevinOptimizer, reflect_


@pytest.mark.parametrize(
    ("scheme", "friction", "mass", "burn_in"),
    [("baoa", 2.0, 2.0, 0), ("paper", 0.5, 0.25, 150)],
)
def test_free_particle_velocity_autocorrelation(scheme, friction, mass, burn_in):
    # Exact decay per step: baoa a = exp(-friction dt) (mass independent: friction is a rate);
    # paper b = 1 - friction dt / m. Both are 0.8187 vs 0.8 here, which differ by up to 0.04.
    torch.manual_seed(10)
    dt, n_lags = 0.1, 20
    x = torch.nn.Parameter(torch.zeros(100_000))
    opt = LangevinOptimizer([x], dt=dt, temperature=1.0, friction=friction, mass=mass, scheme=scheme)
    # baoa starts stationary (Maxwell-Boltzmann at kT); the paper scheme relaxes to its lower
    # kT_eff, within 0.8^300 of it after the burn-in.
    _run(opt, x, torch.zeros_like, burn_in)
    v = opt.state[x]["velocity"]
    v0 = v.clone()
    corr = []
    for _ in range(n_lags):
        _run(opt, x, torch.zeros_like, 1)
        corr.append((v0 * v).mean().item() / v0.square().mean().item())
    rate = math.exp(-friction * dt) if scheme == "baoa" else 1 - friction * dt / mass
    # Var(v_0 v_n) / <v^2>^2 = 1 + r^(2n) <= 2 for a Gaussian AR(1), so each lag has
    # sd <= sqrt(2 / 1e5) = 0.0045; 0.02 is 4.4 sigma (P < 2e-4 over 20 lags) and half the gap
    # between the two conventions.
    expected = [rate ** (n + 1) for n in range(n_lags)]
    assert np.allclose(corr, expected, rtol=0, atol=0.02)


def _double_well(x: torch.Tensor, c: float = 2.0) -> torch.Tensor:
    """dU/dx for U = c (x^2 - 1/2)^2."""
    return 4 * c * x * (x * x - 0.5)


def _double_well_cdf(kt: float, c: float = 2.0):
    """CDF of exp(-U/kT) on (-1, 1), normalised numerically on a fine grid."""
    grid = np.linspace(-1.0, 1.0, 20_001)
    cdf = integrate.cumulative_trapezoid(np.exp(-c * (grid**2 - 0.5) ** 2 / kt), grid, initial=0.0)
    cdf /= cdf[-1]
    return lambda y: np.interp(y, grid, cdf)


def _double_well_sample(n: int, dtype: torch.dtype, seed: int, kt: float = 0.5) -> np.ndarray:
    """Final positions of n independent walkers after t = 20 (walls at +/-1, baoa)."""
    torch.manual_seed(seed)
    x = torch.nn.Parameter(torch.rand(n, dtype=dtype) * 2 - 1)
    opt = LangevinOptimizer([x], dt=0.05, temperature=kt, friction=1.0, bounds=(-1.0, 1.0))
    # From uniform starts the symmetric wells need only intra-well relaxation (~1/friction);
    # t = 20 also leaves many barrier crossings (barrier 0.5 = kT).
    _run(opt, x, _double_well, 400)
    out = x.detach().double().numpy()
    assert np.abs(out).max() < 1.0
    return out


def test_double_well_between_walls_samples_boltzmann():
    # 1e5 independent walkers, one sample each: the KS test at significance 1e-3 resolves a CDF
    # error of ~1.95/sqrt(1e5) = 0.006. The dt = 0.05 bias was below 0.0012 with 4e5 walkers.
    sample = _double_well_sample(100_000, torch.float32, seed=11)
    assert stats.kstest(sample, _double_well_cdf(0.5)).pvalue > 1e-3


def test_float32_and_float64_sample_the_same_distribution():
    # Two independent samples of 2e4 walkers: a two-sample KS test at significance 1e-3
    # (resolves CDF differences of ~0.02). float32 round-off must not bias the walls or wells.
    single = _double_well_sample(20_000, torch.float32, seed=12)
    double = _double_well_sample(20_000, torch.float64, seed=13)
    assert stats.ks_2samp(single, double).pvalue > 1e-3
    assert stats.kstest(double, _double_well_cdf(0.5)).pvalue > 1e-3


def test_each_param_group_holds_its_own_temperature():
    torch.manual_seed(14)
    k, n = 1.0, 50_000
    cold, hot = (torch.nn.Parameter(torch.zeros(n)) for _ in range(2))
    groups = [{"params": [cold], "temperature": 0.5, "mass": 1.0}, {"params": [hot], "temperature": 2.0, "mass": 3.0}]
    opt = LangevinOptimizer(groups, dt=0.1, temperature=1.0, friction=1.0)

    def steps(count: int) -> None:
        for _ in range(count):
            for p in (cold, hot):
                p.grad = k * p.detach()
            opt.step()

    steps(100)  # t = 10: relaxed to exp(-10)
    sums = np.zeros((2, 2))
    for _ in range(10):  # 2 time units apart: ~independent (correlation e^-2)
        steps(20)
        for row, (p, group) in enumerate(zip((cold, hot), groups)):
            kt, v = group["temperature"], opt.state[p]["velocity"]
            sums[row] += [k * p.detach().square().mean().item() / kt, group["mass"] * v.square().mean().item() / kt]
    # 5e5 samples per group and moment: relative sd sqrt(2 / 5e5) = 0.2%; 2% is 10 sigma, and
    # a shared temperature would be off by >= 60%.
    assert np.allclose(sums / 10, 1.0, rtol=0, atol=0.02)
    # The optimizer-wide kinetic temperature averages the groups' kT: (0.5 + 2) / 2 (one
    # snapshot, relative sd ~0.5%; 3% is 6 sigma).
    assert opt.kinetic_temperature().item() == pytest.approx(1.25, rel=0.03)


def _param() -> list[torch.nn.Parameter]:
    return [torch.nn.Parameter(torch.zeros(3))]


BASE = dict(dt=0.1, temperature=1.0, friction=1.0)


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"dt": 0.0}, "dt"),
        ({"dt": -0.1}, "dt"),
        ({"dt": float("nan")}, "dt"),
        ({"dt": "0.1"}, "dt"),
        ({"temperature": -1e-5}, "temperature"),
        ({"temperature": float("inf")}, "temperature"),
        ({"friction": -1.0}, "friction"),
        ({"mass": 0.0}, "mass"),
        ({"mass": True}, "mass"),
        ({"bounds": (1.0, -1.0)}, "bounds"),
        ({"bounds": (0.0, 0.0)}, "bounds"),
        ({"bounds": (0.0,)}, "bounds"),
        ({"bounds": (-float("inf"), 1.0)}, "bounds"),
        ({"scheme": "verlet"}, "scheme"),
        ({"scheme": "paper", "friction": 2.0}, "friction"),
        ({"scheme": "paper", "friction": 1.5, "dt": 1.0, "mass": 0.5}, "friction"),
        ({"init_velocity": "hot"}, "init_velocity"),
        ({"foreach": "yes"}, "foreach"),
        ({"fused": 1}, "fused"),
        ({"capturable": "no"}, "capturable"),
        ({"noise": "mt19937"}, "noise"),
        ({"fused": True, "foreach": True}, "foreach"),
        ({"fused": True, "capturable": True}, "capturable"),
        ({"generator": 0}, "generator"),
    ],
)
def test_validation_errors_name_the_key(overrides, key):
    with pytest.raises(ValueError, match=key):
        LangevinOptimizer(_param(), **{**BASE, **overrides})


def test_hyperparameters_changed_by_a_schedule_are_validated_at_the_next_step():
    x = torch.nn.Parameter(torch.zeros(3))
    opt = LangevinOptimizer([x], **BASE)
    x.grad = torch.zeros_like(x)
    opt.step()
    for key, value in (("dt", -1.0), ("friction", float("nan")), ("mass", "1"), ("bounds", (2.0, 1.0)),
                       ("scheme", "leapfrog")):
        opt.param_groups[0][key] = value
        with pytest.raises(ValueError, match=key):
            opt.step()
        opt.param_groups[0][key] = {**BASE, "mass": 1.0, "bounds": None, "scheme": "baoa"}[key]
    opt.step()


def test_validation_of_groups_params_and_walls():
    with pytest.raises(ValueError, match="mass"):
        LangevinOptimizer([{"params": _param(), "mass": -1.0}], **BASE)
    with pytest.raises(ValueError, match="params"):
        LangevinOptimizer([torch.zeros(3, dtype=torch.int64)], **BASE)
    with pytest.raises(ValueError, match="params"):
        LangevinOptimizer([torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(3, device="meta"))],
                          **BASE)
    with pytest.raises(ValueError, match="bounds"):
        reflect_(torch.zeros(2), torch.zeros(2), 1.0, 1.0)


class _Regressor(L.LightningModule):
    """A plain MLP whose squared error is the potential energy of its weights."""

    def __init__(self) -> None:
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(1, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
        self.energies: list[torch.Tensor] = []

    def training_step(self, batch, batch_idx):
        x, y = batch
        energy = ((self.net(x) - y) ** 2).sum()
        self.energies.append(energy.detach())
        return energy

    def configure_optimizers(self):
        return LangevinOptimizer(self.parameters(), dt=0.05, temperature=1e-4, friction=1.0, bounds=(-1.0, 1.0))


@pytest.mark.filterwarnings("ignore::UserWarning")  # Lightning's num_workers / batch-size hints
def test_plain_model_trains_in_a_lightning_loop():
    L.seed_everything(15, verbose=False)
    x = torch.linspace(-2, 2, 64)[:, None]
    batches = [(x, torch.sin(x))] * 300  # full batch, 300 steps in one epoch
    model = _Regressor()  # Linear init is within (-1, 1): fan_in 1 -> U(-1, 1), 16 -> U(-1/4, 1/4)
    trainer = L.Trainer(
        max_epochs=1, accelerator="cpu", logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False,
    )
    trainer.fit(model, torch.utils.data.DataLoader(batches, batch_size=None))
    assert trainer.global_step == 300
    energies = torch.stack(model.energies)
    # kT = 1e-4 with 49 weights: thermal energy ~ 49 kT / 2 ~ 2e-3, far below the start (~15).
    assert energies[-20:].mean() < 0.05 * energies[0]
    assert all(bool((p.abs() < 1).all()) for p in model.parameters())
