"""Replica spawning at t_w and the correlation functions measured from a real tiny run."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch

from tdlm_lightning.analysis.phases import COLLAPSE_THRESHOLD
from tdlm_lightning.simulation.reporters.correlations import CorrelationMonitor
from tdlm_lightning.simulation.reporters.spawner import ReplicaSpawner
from tdlm_lightning.physics.observables import cross_sample_pairs, within_sample_pairs
from tdlm_lightning.run import build_run, execute

N_SAMPLES, N_REPLICAS = 3, 4


@pytest.fixture(scope="module")
def spawned_run(tmp_path_factory):
    """N_s = 3 samples, N_r = 4 replicas spawned at t_w = 0.2, run to t_max = 3."""
    from conftest import TINY, compose

    cfg = compose(TINY + [f"replicas.n_samples={N_SAMPLES}", f"replicas.n_replicas={N_REPLICAS}", "replicas.t_w=0.2",
                          "t_max=3.0", "observe.overlap_times=[0,2.8]", "dynamics.temperature=1e-3",
                          "logger.tensorboard=true"])
    run_dir = tmp_path_factory.mktemp("spawned")
    run = build_run(cfg, run_dir)
    optimizer_before = None

    class Probe(ReplicaSpawner):
        """Records the optimizer, parameters, kinetic temperature and spin velocities before the spawn."""

        def report(self, view):
            nonlocal optimizer_before
            if view.step == self.t_w_step and view.n_replicas == 1:
                optimizer = run.trainer.optimizers[0]
                optimizer_before = (optimizer, [id(p) for p in run.machine.parameters()],
                                    float(view.kinetic_temperature()), view.velocities().S.clone())
            super().report(view)

    reporters = run.machine.reporters
    index = next(i for i, r in enumerate(reporters) if isinstance(r, ReplicaSpawner))
    spawner = reporters[index]
    assert spawner.t_w_step == 20  # t_w = 0.2 at dt = 0.01, converted by the config
    assert spawner.velocities == "maxwell" and spawner.recorder is not None  # the defaults, wired by the run
    reporters[index] = Probe(run.simulation, N_REPLICAS, spawner.t_w_step, recorder=spawner.recorder)
    execute(run)
    return run, run_dir, pd.read_csv(run_dir / "metrics.csv"), optimizer_before


def rows(frame, quantity, t_w=0.2):
    return frame[(frame.quantity == quantity) & (frame.t_w == t_w)]


def test_spawn_keeps_optimizer_parameters_and_step_count(spawned_run):
    run, _, _, before = spawned_run
    optimizer, param_ids, _, _ = before
    assert run.trainer.optimizers[0] is optimizer
    assert [id(p) for p in run.machine.parameters()] == param_ids
    assert run.simulation.n_total == N_SAMPLES * N_REPLICAS
    assert run.simulation.md_step == run.simulation.total_steps == 300
    for p in run.machine.parameters():
        velocity = optimizer.state[p]["velocity"]
        assert velocity.shape == p.shape


def test_identical_replicas_at_spawn(spawned_run):
    """At t = 0 every replica equals its sample: q_l = c_l(0, t_w) = <S_l^2>, Q_l = C_l(0, t_w)."""
    run, _, frame, _ = spawned_run
    monitor = next(r for r in run.machine.reporters if isinstance(r, CorrelationMonitor))
    snapshot_S = monitor.snapshots[0.2][0]  # [L-1, R, M, N]
    mean_square = snapshot_S.double().square().mean(dim=(2, 3)).mean(dim=1).numpy()
    for spin, auto in (("q", "c"), ("Q", "C")):
        q0 = rows(frame, spin).query("t == 0").sort_values("layer")
        c0 = rows(frame, auto).query("t == 0").sort_values("layer")
        # float32 state, sums accumulated in float64: agreement to float32 round-off.
        np.testing.assert_allclose(q0["mean"].to_numpy(), c0["mean"].to_numpy(), rtol=1e-5)
    q0 = rows(frame, "q").query("t == 0 and layer > 0").sort_values("layer")
    np.testing.assert_allclose(q0["mean"].to_numpy(), mean_square, rtol=1e-5)


def test_replicas_decorrelate_after_the_spawn(spawned_run):
    _, _, frame, _ = spawned_run
    for quantity in ("q", "Q"):
        r = rows(frame, quantity)
        start = r[r.t == 0].set_index("layer")["mean"]
        end = r[r.step == r.step.max()].set_index("layer")["mean"]
        assert (end < start).all(), quantity


def test_cross_sample_overlaps_vanish_and_overlaps_file_layout(spawned_run):
    run, run_dir, _, _ = spawned_run
    data = np.load(run_dir / "overlaps.npz")
    R = N_SAMPLES * N_REPLICAS
    assert data["Q"].shape == (2, run.machine.hparams.depth, R, R)
    assert data["q"].shape == data["q_test"].shape == (2, run.machine.hparams.depth - 1, R, R)
    np.testing.assert_allclose(data["t"], [0.0, 2.8])
    assert list(data["sample_of_replica"]) == [s for s in range(N_SAMPLES) for _ in range(N_REPLICAS)]
    # J_1 of different samples started as independent U(-1,1) draws and moved little by t_w:
    # Q^{ab} is a mean of D = N*N0 products with std 1/(3 sqrt(D)); allow 5 std.
    D = run.machine.hparams.width * run.machine.hparams.n_input
    Q1 = torch.from_numpy(data["Q"][0, 0])
    cross = cross_sample_pairs(Q1, N_SAMPLES, N_REPLICAS)
    assert cross.abs().max() < 5 / (3 * math.sqrt(D))
    within = within_sample_pairs(Q1, N_SAMPLES, N_REPLICAS)
    assert within.min() > 0.25  # identical replicas: <J^2> ~ 1/3


def test_tidy_file_tensorboard_and_figures_agree(spawned_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    _, run_dir, frame, _ = spawned_run
    events = EventAccumulator(str(run_dir / "tensorboard"))
    events.Reload()
    logged = {e.step: e.value for e in events.Scalars("q/tw=0.2/l02")}
    table = rows(frame, "q").query("layer == 2").set_index("step")["mean"]
    assert set(logged) == set(table.index)
    np.testing.assert_allclose([logged[s] for s in table.index], table.to_numpy(), rtol=1e-6)
    for name in ("training", "c_layers_tw0.2", "q_layers_tw0.2", "q_star_profile"):
        assert (run_dir / "figures" / f"{name}.png").stat().st_size > 1000
    layers = pd.read_csv(run_dir / "layers.csv")
    last = rows(frame, "q").query("layer > 0")
    last = last[last.step == last.step.max()].sort_values("layer")
    np.testing.assert_allclose(layers.q_star, last["mean"])  # the phases: the test below


def test_mean_square_and_normalised_overlap_are_logged_and_sane(spawned_run):
    """<S_l^2>(t) from t = 0 on the training clock, q_normalised after the spawn, both in layers.csv."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run, run_dir, frame, _ = spawned_run
    depth = run.machine.hparams.depth
    s2 = frame[frame.quantity == "S2"]
    energy_steps = set(frame[frame.quantity == "energy"].step)
    assert set(s2.step) == energy_steps and s2.step.min() == 0 and (s2.t_w == 0).all()
    assert sorted(s2.layer.unique()) == list(range(depth))  # 0 = mean over the hidden layers 1..L-1
    assert ((s2["mean"] >= 0) & (s2["mean"] <= 1)).all()
    wide = s2.pivot_table(index="step", columns="layer", values="mean")
    np.testing.assert_allclose(wide[0], wide[list(range(1, depth))].mean(axis=1), rtol=1e-6)
    # At t = 0 the spins are U(-1, 1): <S^2> = 1/3 within a few std of a mean over M N elements.
    assert (wide.loc[0] - 1 / 3).abs().max() < 0.05
    # At t_max, S2 is the diagonal of the saved overlap matrices, averaged over all replicas.
    q_end = np.load(run_dir / "overlaps.npz")["q"][-1]  # [L-1, R, R] at t = 2.8, the last step
    diagonal = np.diagonal(q_end, axis1=1, axis2=2).mean(axis=1)
    np.testing.assert_allclose(wide.loc[run.simulation.total_steps, 1:].to_numpy(), diagonal, rtol=1e-5)

    qn = rows(frame, "q_normalised")
    assert set(qn.step) == set(rows(frame, "q").step)
    assert (qn["mean"].abs() <= 1 + 1e-6).all()
    np.testing.assert_allclose(qn.query("t == 0")["mean"], 1.0, atol=1e-6)  # identical replicas

    layers = pd.read_csv(run_dir / "layers.csv")
    assert {"s2_star", "s2_star_sem", "q_star_normalised", "q_star_normalised_sem"} <= set(layers.columns)
    final = wide.loc[run.simulation.total_steps]
    np.testing.assert_allclose(layers.s2_star, final.loc[layers.layer].to_numpy())
    assert ((layers.s2_star >= 0) & (layers.s2_star <= 1)).all()
    assert (layers.q_star_normalised.abs() <= 1 + 1e-6).all()
    # |q^ab| <= sqrt(q^aa q^bb) <= (q^aa + q^bb) / 2, so the pair mean q_l* is at most <S_l^2>.
    assert (layers.q_star <= layers.s2_star + 1e-6).all()
    # The phase follows the two axes of `analysis.phases`: size, then the self-normalised overlap.
    collapsed = layers.s2_star < COLLAPSE_THRESHOLD
    assert (layers.phase[collapsed] == "collapsed").all()
    solid = ~collapsed & (layers.q_star_normalised >= 1 / math.e)
    assert (layers.phase[solid] == "solid").all()
    assert (layers.phase[~collapsed & ~solid] == "liquid").all()

    events = EventAccumulator(str(run_dir / "tensorboard"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"S2/global", "S2/l01", "q_normalised/tw=0.2/l01"} <= tags
    assert (run_dir / "figures" / "S2_layers.png").stat().st_size > 1000


def test_aging_correlations_decay_slower_for_larger_waiting_times(tiny_config, tmp_path):
    """c(t, t_w) decays more slowly for a later t_w (the system cools and slows down).

    friction 0.1 cools the hot random start within t ~ 10, so t_w = 2 (still hot) and t_w = 10
    differ by far more than the sample noise: measured here, c(t, 10)/c(0, 10) ~ 0.9 against
    c(t, 2)/c(0, 2) ~ 0.35-0.65 for t = 1.6-6; the test asks only for the ordering.
    """
    cfg = tiny_config("replicas.n_samples=3", "t_max=40", "observe.t_w_auto=[2,10]", "dynamics.friction=0.1",
                      "observe.points_per_decade=5")
    execute(build_run(cfg, tmp_path / "run"))
    frame = pd.read_csv(tmp_path / "run" / "metrics.csv")
    c = frame[(frame.quantity == "c") & (frame.layer == 0)].pivot_table(index="t", columns="t_w", values="mean")
    c = c.dropna()
    assert len(c) > 10  # the two grids share their points (t counted in whole steps)
    late = c[(c.index >= 1.0)]
    assert len(late) >= 3
    assert (late[10.0] > late[2.0]).all()
    normalised = late / c.iloc[0]
    assert (normalised[10.0] > normalised[2.0]).all()


# --- the quench at t_w, and replicas that inherit their sample's velocities ----------------------


def test_quench_depth_is_recorded_at_the_spawn(spawned_run):
    """T_kin(t_w) / kT just before the spawn: of all degrees of freedom (layer 0, the optimizer's own
    kinetic temperature) and of each hidden layer's spins, in metrics.csv, layers.csv and run.json."""
    import json

    run, run_dir, frame, before = spawned_run
    _, _, kinetic, spin_velocity = before
    kT = run.cfg.dynamics.temperature
    quench = frame[frame.quantity == "quench_depth"].sort_values("layer")
    assert quench.t_w.unique().tolist() == [0.2] and quench.t.unique().tolist() == [0.0]
    assert quench.step.unique().tolist() == [20] and quench.layer.tolist() == list(range(run.cfg.machine.depth))
    # Every replica has as many degrees of freedom, so the mean over samples is the global value (the
    # optimizer sums float32 squares, the record float64 ones: they agree to float32 round-off).
    assert quench.query("layer == 0")["mean"].item() == pytest.approx(kinetic / kT, rel=1e-6)
    per_layer = run.cfg.dynamics.mass * spin_velocity.double().square().mean(dim=(1, 2, 3)) / kT
    np.testing.assert_allclose(quench.query("layer > 0")["mean"], per_layer.numpy(), rtol=1e-9)
    layers = pd.read_csv(run_dir / "layers.csv")
    np.testing.assert_allclose(layers.quench_depth, per_layer.numpy(), rtol=1e-9)
    summary = json.loads((run_dir / "run.json").read_text())["summary"]
    assert summary["quench_depth"] == pytest.approx(kinetic / kT, rel=1e-6)
    assert summary["xi_s"] + summary["xi_l"] + summary["xi_c"] == run.cfg.machine.depth


def test_small_fields_and_spin_histograms_are_logged(spawned_run):
    """The share of local fields |h_l| < 0.1 on the training clock and in layers.csv; P(S_l) and the
    cooling figure at the end."""
    from tdlm_lightning.physics.observables import local_fields

    run, run_dir, frame, _ = spawned_run
    small = frame[frame.quantity == "small_fields"]
    assert set(small.step) == set(frame[frame.quantity == "S2"].step)
    fields = local_fields(run.simulation.state, run.simulation.tensors.images)  # the state at t_max
    share = [(h.abs() < 0.1).double().mean(dim=(1, 2)).reshape(N_SAMPLES, N_REPLICAS).mean(dim=1).mean()
             for h in fields]
    layers = pd.read_csv(run_dir / "layers.csv")
    np.testing.assert_allclose(layers.small_fields_star, torch.stack(share).numpy(), rtol=1e-6)
    for name in ("cooling", "small_fields_layers", "spin_histograms"):
        assert (run_dir / "figures" / f"{name}.png").stat().st_size > 1000


def _small_machine(n_samples: int = 2, temperature: float = 1e-3):
    """A simulation on the torch backend with its integrator on the torch stream, seeded."""
    from simulations import small_simulation

    simulation = small_simulation(n_train=12, width=3, n_samples=n_samples, dt=1e-2, temperature=temperature,
                                  friction=1.0, backend="torch", t_max=1.0, seed=5)
    torch.manual_seed(11)  # the integrator's generator is seeded from the global one
    return simulation, simulation.make_optimizer(noise="torch")


def _parent_noise(machine):
    """A torch-stream draw in which every replica gets its sample's noise: what the sample alone would
    draw from the same generator (one draw per element of one replica per sample, repeated N_r times)."""
    from tdlm_lightning.physics.state import REPLICA_DIM

    def draw(source, segments):
        n_r = machine.n_replicas
        pieces = []
        for name, dim in REPLICA_DIM.items():
            p = getattr(machine.state, name)
            shape = list(p.shape)
            shape[dim] //= n_r
            noise = torch.randn(shape, generator=source.generator, dtype=p.dtype)
            pieces.append(noise.repeat_interleave(n_r, dim=dim).flatten())
        flat = torch.cat(pieces)
        assert sum(shape.numel() for _, shape, _ in segments) == flat.numel()  # the step's noise is the state's
        views, start = [], 0
        for _, shape, std in segments:
            views.append(flat[start:start + shape.numel()].view(shape) * std)
            start += shape.numel()
        return views

    return draw


def _state(simulation):
    return [p.detach().clone() for p in simulation.state] + [v.clone() for v in simulation.velocities()]


@pytest.mark.parametrize("velocities", ["inherit", "maxwell"])
def test_inherited_velocities_and_the_same_noise_reproduce_the_parent_bit_for_bit(monkeypatch, velocities):
    """Replicas of one sample differ only through their noise. Given their sample's velocities and,
    step by step, the noise the sample alone would draw, every replica follows the unspawned sample
    bit for bit; with fresh Maxwell velocities (the control) none does."""
    from tdlm_lightning.md.noise import NoiseSource
    from tdlm_lightning.physics.state import REPLICA_DIM

    n_r, before, after = 3, 7, 25
    parent, _ = _small_machine()
    monkeypatch.setattr(NoiseSource, "draw", _parent_noise(parent))
    parent.advance(before + after)
    expected = _state(parent)

    spawned, _ = _small_machine()
    monkeypatch.setattr(NoiseSource, "draw", _parent_noise(spawned))
    spawned.advance(before)
    spawned.spawn_replicas(n_r, velocities)
    spawned.advance(after)
    got = _state(spawned)

    dims = list(REPLICA_DIM.values()) * 2
    for want, have, dim in zip(expected, got, dims):
        for r in range(n_r):
            replica = have.index_select(dim, torch.arange(r, have.shape[dim], n_r))  # replica r of every sample
            assert torch.equal(replica, want) == (velocities == "inherit")


def test_inherited_replicas_start_with_their_samples_velocities_and_part_by_their_noise():
    """On the default (philox) stream each replica draws its own noise: inherited replicas start
    identical, positions and velocities, and differ after one step; at kT = 0 (no noise) they never do."""
    from tdlm_lightning.physics.state import REPLICA_DIM

    for temperature, part in ((1e-3, True), (0.0, False)):
        simulation, _ = _small_machine(temperature=temperature)
        optimizer = simulation.make_optimizer()
        assert optimizer.noise_stream == "philox"
        simulation.advance(5)
        parents = _state(simulation)
        simulation.spawn_replicas(2, "inherit")
        for want, have, dim in zip(parents, _state(simulation), list(REPLICA_DIM.values()) * 2):
            assert torch.equal(have, want.repeat_interleave(2, dim=dim))
        simulation.advance(1)
        S = simulation.state.S  # [L-1, R, N, M], replicas 2s and 2s + 1 of sample s
        assert (not torch.equal(S[:, 0::2], S[:, 1::2])) == part


def test_an_inheriting_run_from_the_spawn_checkpoint_keeps_the_temperature_a_maxwell_spawn_quenches(
        tiny_config, tmp_path):
    """replicas.velocities reaches the spawn, and the `inherit` control starts from the `maxwell`
    run's before_t_w.ckpt (the workflow of spawn_after_cooling_cpu): the same quench depth is
    recorded, and right after the spawn the kinetic temperature is the machine's own with
    `inherit` and about kT with `maxwell`: fresh velocities for 6 x 3,416 degrees of freedom give
    T_kin / kT = 1 within sqrt(2 / 20496) ~ 0.01; the tolerance 0.2 leaves room for the one step
    of forces between the spawn and the measurement."""
    runs = {"maxwell": [], "inherit": ["ckpt_path=" + str(tmp_path / "maxwell" / "checkpoints" / "before_t_w.ckpt")]}
    kinetic = {}
    for velocities, extra in runs.items():
        cfg = tiny_config("replicas.n_replicas=3", "replicas.t_w=0.5", "t_max=0.51", "dynamics.temperature=1e-4",
                          f"replicas.velocities={velocities}", *extra)
        execute(build_run(cfg, tmp_path / velocities))
        frame = pd.read_csv(tmp_path / velocities / "metrics.csv")
        depth = frame[(frame.quantity == "quench_depth") & (frame.layer == 0)]["mean"].item()
        after = frame[frame.quantity == "kinetic_temperature"].sort_values("step")["mean"].iloc[-1] / 1e-4
        kinetic[velocities] = depth, after
    assert kinetic["maxwell"][0] == pytest.approx(kinetic["inherit"][0], rel=1e-12)  # the same state at t_w
    assert kinetic["maxwell"][0] > 10  # hot before the spawn: a deep quench
    assert kinetic["maxwell"][1] == pytest.approx(1.0, abs=0.2)
    assert kinetic["inherit"][1] == pytest.approx(kinetic["inherit"][0], rel=0.2)


def test_an_unknown_velocities_choice_is_refused_before_any_compute(tiny_config, tmp_path):
    from tdlm_lightning.config import ConfigError

    cfg = tiny_config("replicas.n_replicas=2", "replicas.t_w=0.5", "replicas.velocities=keep")
    with pytest.raises(ConfigError, match="replicas.velocities"):
        build_run(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()
