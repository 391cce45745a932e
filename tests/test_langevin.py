"""LangevinOptimizer basics: equipartition, walls, energy conservation, reproducibility.

Statistical checks use >= 1e5 independent walkers in one tensor; each tolerance is derived in a
comment from the number of effectively independent samples. Potentials are set as p.grad
directly (dU/dx), which is what any model's backward() produces.
"""

from __future__ import annotations

import copy
import io
import math

import pytest
import torch
from scipy import stats

from conftest import NATIVE_PROBLEM, needs_native as native, run_langevin as _run

from tdlm_lightning.md import LangevinOptimizer, fused, reflect_


def _snapshots(opt, x, dudx, burn_in: int, n_snap: int, every: int, observable) -> float:
    """Mean of ``observable(x, v)`` over n_snap snapshots taken every ``every`` steps after burn-in."""
    _run(opt, x, dudx, burn_in)
    total = 0.0
    for _ in range(n_snap):
        _run(opt, x, dudx, every)
        total += float(observable(x.detach(), opt.state[x]["velocity"]))
    return total / n_snap


@pytest.mark.parametrize(("bounds", "fused_step"), [(None, False), ((-10.0, 10.0), None)])  # torch stream, default
def test_equipartition_harmonic_baoa(bounds, fused_step):
    # U = k x^2/2 with m != 1: BAOA samples Var(x) = kT/k and <m v^2> = kT exactly at any dt.
    torch.manual_seed(0)
    k, m, kt, dt = 4.0, 2.5, 0.7, 0.1
    x = torch.nn.Parameter(torch.zeros(100_000))
    opt = LangevinOptimizer([x], dt=dt, temperature=kt, friction=1.0, mass=m, bounds=bounds, fused=fused_step)
    dudx = lambda y: k * y  # noqa: E731
    # Burn-in t = 10 (relaxation ~ exp(-friction t) = 5e-5). Snapshots 2 time units apart are
    # ~independent (correlation exp(-2) = 0.14): 10 x 1e5 samples, so each second moment has a
    # relative sd of sqrt(2 / 1e6) ~ 0.15%; 1.5% is a 10-sigma band that still catches a 2% error.
    pot = _snapshots(opt, x, dudx, 100, 10, 20, lambda y, v: k * y.square().mean() / kt)
    kin = _snapshots(opt, x, dudx, 0, 10, 20, lambda y, v: m * v.square().mean() / kt)
    assert pot == pytest.approx(1.0, abs=0.015)
    assert kin == pytest.approx(1.0, abs=0.015)


def test_constant_force_between_walls_samples_truncated_exponential():
    # U = -h x on (-1, 1): p(x) ~ exp(h x / kT), <x> = coth(h/kT) - kT/h.
    torch.manual_seed(1)
    h, kt, eps = 2.0, 1.0, 1e-3
    bh = h / kt
    x = torch.nn.Parameter(torch.rand(100_000) * 2 - 1)
    opt = LangevinOptimizer([x], dt=0.05, temperature=kt, friction=1.0, bounds=(-1.0, 1.0))
    dudx = lambda y: torch.full_like(y, -h)  # noqa: E731
    _run(opt, x, dudx, 300)
    means, near_wall, on_or_out = [], 0, 0
    for _ in range(10):
        _run(opt, x, dudx, 20)
        y = x.detach()
        means.append(y.mean().item())
        near_wall += int(((1 - y.abs()) < eps).sum())
        on_or_out += int((y.abs() >= 1).sum())
    assert on_or_out == 0
    # sd(x) = 0.42, so one snapshot's mean has sd 1.3e-3 and 10 snapshots 1 time unit apart
    # (~independent) 4e-4. The measured dt=0.05 discretisation bias of BAOA with walls is
    # ~1.5e-3; 5e-3 is ~1.4% of a kT error, so a wrong wall or temperature fails.
    assert sum(means) / len(means) == pytest.approx(1 / math.tanh(bh) - 1 / bh, abs=5e-3)
    # Exact mass within eps of either wall: about eps (p(1) + p(-1)) = 2.07e-3, i.e. ~2070
    # expected counts in 1e6 samples (Poisson sd 45, 2.2%); 10% is 4.5 sigma. Clamping instead
    # of reflecting piles ~25x this mass on the wall.
    exact = (math.exp(bh) - math.exp(bh * (1 - eps)) + math.exp(-bh * (1 - eps)) - math.exp(-bh)) / (
        2 * math.sinh(bh)
    )
    assert near_wall / 1e6 == pytest.approx(exact, rel=0.10)


def test_free_particles_between_walls_stay_uniform_with_no_mass_on_the_walls():
    # U = 0 on (-1, 1): the uniform density is stationary, and the walls must neither pile
    # walkers onto themselves nor push them away.
    torch.manual_seed(8)
    x = torch.nn.Parameter(torch.rand(100_000) * 2 - 1)
    opt = LangevinOptimizer([x], dt=0.05, temperature=1.0, friction=1.0, bounds=(-1.0, 1.0))
    _run(opt, x, torch.zeros_like, 100)  # t = 5: each walker crosses the box (|v| ~ 1) a few times
    near, eps = 0, 1e-3
    for _ in range(5):
        _run(opt, x, torch.zeros_like, 20)
        y = x.detach().double()
        # KS against U(-1, 1) at significance 1e-3: resolves a CDF error of 1.95/sqrt(1e5) = 0.006.
        assert stats.kstest(y.numpy(), "uniform", args=(-1.0, 2.0)).pvalue > 1e-3
        assert bool((y.abs() < 1).all())
        near += int((1 - y.abs() < eps).sum())
    # Within eps of either wall: 2 eps / 2 of the mass, 100 expected per snapshot, 500 in five
    # (Poisson sd 22); 20% is 4.5 sigma. A clamp instead of the reflection would leave each walker
    # that crossed in the last drift (~1%, 10x that) on a wall.
    assert near / 5e5 == pytest.approx(eps, rel=0.2)


def _mirror(x: float, distance: float, low: float, high: float) -> tuple[float, float]:
    """Event-driven reference: free flight over a signed distance between mirrors -> (x, sign)."""
    sign, left = math.copysign(1.0, distance), abs(distance)
    while True:
        room = high - x if sign > 0 else x - low
        if left <= room:
            return x + sign * left, sign
        left -= room
        x, sign = (high, -1.0) if sign > 0 else (low, 1.0)


def test_bounce_preserves_speed_and_mirrors_position():
    dt = 0.1
    x0 = torch.tensor([0.9, 0.9, -0.95, 0.2, 0.0, 0.5], dtype=torch.float64)
    v0 = torch.tensor([10.0, 1e4, -37.0, 0.3, -12345.6, 0.0], dtype=torch.float64)
    x = torch.nn.Parameter(x0.clone())
    opt = LangevinOptimizer([x], dt=dt, temperature=0.0, friction=0.0, bounds=(-1.0, 1.0))
    opt.state[x]["velocity"].copy_(v0)
    x.grad = torch.zeros_like(x)
    opt.step()
    v = opt.state[x]["velocity"]
    expected = [_mirror(a, dt * b, -1.0, 1.0) for a, b in zip(x0.tolist(), v0.tolist())]
    assert x.detach().tolist() == pytest.approx([e[0] for e in expected], abs=1e-9)
    # |v|, hence the kinetic energy, is unchanged; its sign is the reference's final direction.
    assert torch.equal(v, v0.abs() * torch.tensor([e[1] for e in expected], dtype=torch.float64))
    assert v[0] == -10.0 and v[3] == 0.3  # one bounce flips, no bounce keeps


def test_reflect_keeps_interior_bits_and_open_interval():
    x = torch.tensor([0.25, -0.999, 1e-30, 1.0, -1.0, 3.0, 5.0, 1.5], dtype=torch.float32)
    v = torch.tensor([1.0, -2.0, 3.0, 4.0, -5.0, 6.0, 7.0, 8.0], dtype=torch.float32)
    interior = x.clone()[:3]
    reflect_(x, v, -1.0, 1.0)
    assert torch.equal(x[:3], interior) and torch.equal(v[:3], torch.tensor([1.0, -2.0, 3.0]))
    assert bool((x.abs() < 1).all())  # 1.0, -1.0, 3.0 (folds onto -1) and 5.0 (onto +1) moved inside
    assert x[3] == torch.nextafter(torch.tensor(1.0), torch.tensor(0.0))
    assert x[7] == 0.5 and v[7] == -8.0  # one bounce at +1


def _double_well(c: float):
    """U = c (x^2 - 1/2)^2 and its derivative."""
    return (lambda y: c * (y * y - 0.5) ** 2), (lambda y: 4 * c * y * (y * y - 0.5))


def test_baoa_conserves_energy_to_second_order_at_zero_temperature():
    u, dudx = _double_well(1.0)
    m, t_end = 1.5, 5.0
    g = torch.Generator().manual_seed(2)
    x0 = torch.rand(64, generator=g, dtype=torch.float64) * 2 - 1
    v0 = torch.randn(64, generator=g, dtype=torch.float64)

    def max_error(dt: float) -> float:
        x = torch.nn.Parameter(x0.clone())
        opt = LangevinOptimizer([x], dt=dt, temperature=0.0, friction=0.0, mass=m)
        opt.state[x]["velocity"].copy_(v0)
        v = opt.state[x]["velocity"]

        def energy():  # the stored v is v(t - dt/2); the on-step velocity adds half a kick
            y = x.detach()
            return 0.5 * m * (v - 0.5 * dt * dudx(y) / m) ** 2 + u(y)

        e0, worst = energy(), torch.zeros(64, dtype=torch.float64)
        for _ in range(round(t_end / dt)):
            x.grad = dudx(x.detach())
            opt.step()
            worst = torch.maximum(worst, (energy() - e0).abs())
        return worst.max().item()

    coarse, fine = max_error(0.02), max_error(0.01)
    assert coarse < 1e-2  # ~(omega dt)^2 E = 1e-3 E with E up to ~5; an O(dt) error is ~10x more
    assert 3.5 < coarse / fine < 4.5  # O(dt^2): halving dt cuts the error ~4x


def test_baoa_is_time_reversible_with_walls():
    _, dudx = _double_well(1.0)
    m, dt, n = 1.5, 0.05, 400
    g = torch.Generator().manual_seed(3)
    x0 = torch.rand(256, generator=g, dtype=torch.float64) * 2 - 1
    v0 = 3 * torch.randn(256, generator=g, dtype=torch.float64)  # fast enough to hit the walls
    x = torch.nn.Parameter(x0.clone())
    opt = LangevinOptimizer([x], dt=dt, temperature=0.0, friction=0.0, mass=m, bounds=(-1.0, 1.0))
    v = opt.state[x]["velocity"]
    v.copy_(v0)
    _run(opt, x, dudx, n)
    assert (x.detach() - x0).abs().max() > 0.1
    # Reverse the on-step velocity: the stored one is v(t - dt/2), so v <- -(v + dt F/m).
    v.add_(dudx(x.detach()), alpha=-dt / m).neg_()
    _run(opt, x, dudx, n)
    assert torch.allclose(x.detach(), x0, rtol=0, atol=1e-10)
    assert torch.allclose(-(v - dt * dudx(x.detach()) / m), v0, rtol=0, atol=1e-9)


def _two_group_setup(dtype: torch.dtype, foreach: bool | None = None, seed: int = 0, noise: str | None = None,
                     fused_step: bool | None = False):
    """Three params in two groups: walls + baoa + a mass, and the paper scheme (all T > 0)."""
    torch.manual_seed(seed)
    a = torch.nn.Parameter(torch.rand(3, 4, dtype=dtype) * 2 - 1)
    b = torch.nn.Parameter(torch.rand(5, dtype=dtype) * 2 - 1)
    c = torch.nn.Parameter(torch.randn(7, dtype=dtype))
    groups = [
        {"params": [a, b], "bounds": (-1.0, 1.0), "mass": 2.0},
        {"params": [c], "scheme": "paper", "friction": 0.3},
    ]
    opt = LangevinOptimizer(groups, dt=0.1, temperature=0.5, friction=1.0, foreach=foreach, noise=noise,
                            fused=fused_step)
    return opt, [a, b, c]


def _steps(opt, params, n: int) -> None:
    for _ in range(n):
        for p in params:
            p.grad = 3.0 * p.detach()
        opt.step()


@pytest.mark.parametrize(("noise", "fused_step"), [("torch", False), pytest.param("torch", True, marks=native),
                                                   pytest.param("philox", True, marks=native),
                                                   pytest.param("philox", False, marks=native)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_seed_determinism_and_exact_resume(dtype, noise, fused_step):
    opt1, p1 = _two_group_setup(dtype, noise=noise, fused_step=fused_step)
    opt2, p2 = _two_group_setup(dtype, noise=noise, fused_step=fused_step)
    opt3, p3 = _two_group_setup(dtype, seed=1, noise=noise, fused_step=fused_step)
    assert opt1.noise_stream == noise and opt1.fused == fused_step
    for opt, ps in ((opt1, p1), (opt2, p2), (opt3, p3)):
        _steps(opt, ps, 7)
    assert all(torch.equal(u, w) for u, w in zip(p1, p2))
    assert not torch.equal(p1[2], p3[2])

    buffer = io.BytesIO()  # through torch.save/load, as a Lightning checkpoint would go
    torch.save(opt1.state_dict(), buffer)
    saved = [p.detach().clone() for p in p1]
    _steps(opt1, p1, 5)

    other = "torch" if noise == "philox" else ("philox" if NATIVE_PROBLEM is None else "torch")
    fresh, q = _two_group_setup(dtype, seed=123, noise=other, fused_step=fused_step)  # the state brings its stream
    with torch.no_grad():
        for p, s in zip(q, saved):
            p.copy_(s)
    buffer.seek(0)
    fresh.load_state_dict(torch.load(buffer, weights_only=True))
    _steps(fresh, q, 5)
    for u, w in zip(p1, q):
        assert torch.equal(u, w)
        assert torch.equal(opt1.state[u]["velocity"], fresh.state[w]["velocity"])
    assert fresh.noise_stream == noise


@native
def test_the_default_stream_is_philox_whatever_the_step_and_continues_where_no_kernel_runs(monkeypatch):
    """The stream is physics, the step an implementation: fused, eager and foreach steps all take
    philox where the kernels build; where none runs (no compiler) the default is torch's, and a
    state on the philox stream continues there through torch operations, bit for bit."""
    for flags in ({"fused_step": None}, {"fused_step": True}, {"fused_step": False}, {"foreach": True, "fused_step": None}):
        opt, _ = _two_group_setup(torch.float64, **flags)
        assert opt.noise_stream == "philox" and opt.fused == (flags["fused_step"] is not False and "foreach" not in flags)
    opt, params = _two_group_setup(torch.float64, fused_step=None)
    _steps(opt, params, 3)
    state, saved = copy.deepcopy(opt.state_dict()), [p.detach().clone() for p in params]
    _steps(opt, params, 4)
    monkeypatch.setattr(fused, "problem", lambda device: "no compiler here")  # as where the kernels do not build
    fresh, q = _two_group_setup(torch.float64, fused_step=None)
    assert not fresh.fused and fresh.noise_stream == "torch"
    with torch.no_grad():
        for p, s in zip(q, saved):
            p.copy_(s)
    fresh.load_state_dict(state)
    assert fresh.noise_stream == "philox"
    _steps(fresh, q, 4)
    assert all(torch.equal(u, w) for u, w in zip(params, q))
    with pytest.raises(ValueError, match="fused=True.*no compiler here"):
        _two_group_setup(torch.float64, fused_step=True)


def test_load_state_dict_without_generator_is_rejected():
    opt, _ = _two_group_setup(torch.float64)
    state = opt.state_dict()
    del state["generator"]
    with pytest.raises(ValueError, match="generator"):
        opt.load_state_dict(state)


def test_foreach_and_loop_paths_are_bit_identical():
    runs = []
    for foreach in (True, False):
        opt, params = _two_group_setup(torch.float64, foreach=foreach)
        # Mixed dtypes in one group exercise the per-dtype buckets and noise buffers.
        extra = [torch.nn.Parameter(torch.rand(6, dtype=dtype) * 2 - 1) for dtype in (torch.float32, torch.float64)]
        opt.add_param_group({"params": extra, "bounds": (-1.0, 1.0)})
        _steps(opt, params + extra, 20)
        runs.append([p.detach().clone() for p in params + extra] + [opt.state[p]["velocity"] for p in params + extra])
    assert all(torch.equal(u, w) for u, w in zip(*runs))


def test_params_without_grad_are_skipped():
    opt, (a, b, c) = _two_group_setup(torch.float64)
    before, v_before = b.detach().clone(), opt.state[b]["velocity"].clone()
    a.grad, c.grad = torch.zeros_like(a), torch.zeros_like(c)
    opt.step()
    assert torch.equal(b.detach(), before) and torch.equal(opt.state[b]["velocity"], v_before)


def test_step_evaluates_closure_and_uses_its_gradient():
    x = torch.nn.Parameter(torch.tensor([0.5], dtype=torch.float64))
    opt = LangevinOptimizer([x], dt=0.1, temperature=0.0, friction=0.0, init_velocity="zero")

    def closure():
        opt.zero_grad()
        loss = (2.0 * x).sum()  # dU/dx = 2
        loss.backward()
        return loss

    assert opt.step(closure).item() == 1.0
    # v = -dt * 2 = -0.2, x = 0.5 + dt * v = 0.48
    assert opt.state[x]["velocity"].item() == pytest.approx(-0.2)
    assert x.item() == pytest.approx(0.48)


def test_hyperparameters_are_reread_every_step():
    x = torch.nn.Parameter(torch.zeros(1, dtype=torch.float64))
    opt = LangevinOptimizer([x], dt=0.1, temperature=0.0, friction=0.0)
    opt.state[x]["velocity"].fill_(1.0)
    x.grad = torch.zeros_like(x)
    opt.step()
    opt.param_groups[0]["dt"] = 0.25  # what a scheduler does
    opt.step()
    assert x.item() == pytest.approx(0.35)
    opt.param_groups[0]["temperature"] = -1.0
    with pytest.raises(ValueError, match="temperature"):
        opt.step()


def test_kinetic_energy_and_temperature():
    opt, params = _two_group_setup(torch.float64)
    masses = (2.0, 2.0, 1.0)
    ke = sum(0.5 * m * opt.state[p]["velocity"].square().sum() for m, p in zip(masses, params))
    assert opt.kinetic_energy().shape == () and torch.allclose(opt.kinetic_energy(), ke)
    assert torch.allclose(opt.kinetic_temperature(), 2 * ke / sum(p.numel() for p in params))


def test_initial_velocities_maxwell_or_zero():
    # 1e5 samples: the sample std has relative sd 1/sqrt(2e5) = 0.22%; 1.5% is ~7 sigma.
    torch.manual_seed(4)
    x = torch.nn.Parameter(torch.zeros(100_000))
    opt = LangevinOptimizer([x], dt=0.1, temperature=0.8, friction=1.0, mass=3.2)
    assert opt.state[x]["velocity"].std().item() == pytest.approx(math.sqrt(0.8 / 3.2), rel=0.015)
    torch.manual_seed(4)
    same = LangevinOptimizer([x], dt=0.1, temperature=0.8, friction=1.0, mass=3.2)
    assert torch.equal(same.state[x]["velocity"], opt.state[x]["velocity"])
    zero = LangevinOptimizer([x], dt=0.1, temperature=0.8, friction=1.0, init_velocity="zero")
    assert not zero.state[x]["velocity"].any()


def test_resample_velocities_follows_grown_parameters():
    torch.manual_seed(5)
    x = torch.nn.Parameter(torch.rand(2, 20_000) * 2 - 1)
    opt = LangevinOptimizer([x], dt=0.05, temperature=0.3, friction=1.0, mass=0.5, bounds=(-1.0, 1.0))
    x.grad = torch.zeros_like(x)
    opt.step()
    x.data = x.data.repeat_interleave(3, dim=0)  # replicas, as the TDLM spawns them
    x.grad = torch.zeros_like(x)
    with pytest.raises(RuntimeError, match="resample_velocities"):
        opt.step()
    opt.resample_velocities()
    v = opt.state[x]["velocity"]
    assert v.shape == (6, 20_000)
    assert not torch.equal(v[0], v[1])  # each replica gets its own velocities
    # 1.2e5 samples: relative sd of the std 0.2%; 1.5% is ~7 sigma.
    assert v.std().item() == pytest.approx(math.sqrt(0.3 / 0.5), rel=0.015)
    opt.step()  # noise and wall buffers follow the new shape
    assert bool((x.detach().abs() < 1).all())


def test_paper_scheme_free_particle_kinetic_temperature():
    # m<v^2> = kT dt (2 - gamma) / (2 - gamma dt / m) = 0.0789 kT here, 13x below kT and 21%
    # below the naive kT dt, so the formula's correction factors are tested.
    torch.manual_seed(6)
    kt, dt, gamma, m = 1.0, 0.1, 0.5, 0.5
    x = torch.nn.Parameter(torch.zeros(100_000))
    opt = LangevinOptimizer([x], dt=dt, temperature=kt, friction=gamma, mass=m, scheme="paper", init_velocity="zero")
    # Velocity correlation b^n = 0.9^n: burn-in 100 steps leaves 0.9^200 ~ 1e-9 of the start;
    # snapshots 20 steps apart are independent (0.9^20 = 0.12): 1e6 samples, relative sd of
    # <v^2> 0.14%, so 1.5% is a 10-sigma band.
    kin = _snapshots(opt, x, torch.zeros_like, 100, 10, 20, lambda y, v: m * v.square().mean())
    assert kin == pytest.approx(kt * dt * (2 - gamma) / (2 - gamma * dt / m), rel=0.015)


def test_paper_scheme_harmonic_position_variance():
    # k<x^2> = kT dt (2 - gamma) / (2 - w / (2 - gamma dt/m)), w = k dt^2/m: 0.0836 kT here,
    # 8.6% above the free-particle kinetic value, so the leapfrog correction is resolved.
    torch.manual_seed(7)
    kt, dt, gamma, m, k = 1.0, 0.1, 0.5, 1.0, 40.0
    x = torch.nn.Parameter(torch.zeros(100_000))
    opt = LangevinOptimizer([x], dt=dt, temperature=kt, friction=gamma, mass=m, scheme="paper", init_velocity="zero")
    w = k * dt * dt / m
    # Amplitude decays as exp(-gamma t / 2m): burn-in t = 20 leaves e^-10 of the transient of
    # x^2; snapshots 4 time units apart (correlation ~ e^-2) give ~1e6 independent samples,
    # relative sd ~0.15%; 2% is >10 sigma and well below the 8.6% effect.
    pot = _snapshots(opt, x, lambda y: k * y, 200, 10, 40, lambda y, v: k * y.square().mean())
    assert pot == pytest.approx(kt * dt * (2 - gamma) / (2 - w / (2 - gamma * dt / m)), rel=0.02)
