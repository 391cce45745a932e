"""Graph-replayed MD blocks (`GraphedSteps`) give the eager trajectory, bit for bit, or fall back to it.

Without CUDA the capture is stood in for by `graph_emulation.EmulatedGraphBackend`, which has a
CUDA graph's semantics (Python runs only at capture, tensors are static, host reads during
capture fail, the generator moves on at each replay); with CUDA the same checks also run on
torch.cuda.CUDAGraph. That CUDA accepts a capture is caught at run time by the fallback, tested
here with a failing backend.
"""

from __future__ import annotations

import pytest
import torch
from graph_emulation import EmulatedGraphBackend, HostSyncDuringCapture

from simulations import small_simulation

from tdlm_lightning.md import LangevinOptimizer
from tdlm_lightning.simulation import Simulation
from tdlm_lightning.simulation.cuda_graph import WARMUP_STEPS, GraphedSteps

CHUNKS = (3, 23, 1, 17, 40)  # blocks, remainders, a chunk too short for any block


def machine_and_optimizer(graph: GraphedSteps | None = None, device: str = "cpu"):
    """The torch backend: what a GPU runs (a capturable step is never the compiled CPU one)."""
    simulation = small_simulation(device=device, backend="torch")
    simulation.graphed_steps = graph
    return simulation, simulation.make_optimizer(capturable=True, generator=torch.Generator(device).manual_seed(5))


def trajectory(simulation, optimizer, chunks=CHUNKS, spawn_after: int | None = None):
    """Positions, velocities, cached energies and generator state after each chunk."""
    seen = []
    for i, n in enumerate(chunks):
        simulation.advance(n)
        seen.append((simulation.md_step, [p.detach().clone() for p in simulation.state],
                     [v.clone() for v in simulation.velocities()],
                     simulation.energies().clone(), optimizer.generator.get_state()))
        if i == spawn_after:
            simulation.spawn_replicas(2)  # fresh velocities from the simulation's integrator
    return seen


def assert_same(a, b):
    assert len(a) == len(b)
    for (step_a, x_a, v_a, e_a, g_a), (step_b, x_b, v_b, e_b, g_b) in zip(a, b):
        assert step_a == step_b
        assert all(torch.equal(s, t) for s, t in zip(x_a, x_b)), f"positions differ at step {step_a}"
        assert all(torch.equal(s, t) for s, t in zip(v_a, v_b)), f"velocities differ at step {step_a}"
        assert torch.equal(e_a, e_b), f"energies differ at step {step_a}"
        assert torch.equal(g_a, g_b), f"generator state differs at step {step_a}"


@pytest.mark.parametrize("spawn_after", [None, 1])
def test_replayed_blocks_give_the_eager_trajectory_bit_for_bit(spawn_after):
    eager = trajectory(*machine_and_optimizer(), spawn_after=spawn_after)
    backend = EmulatedGraphBackend()
    graph = GraphedSteps(5, backend)
    graphed = trajectory(*machine_and_optimizer(graph), spawn_after=spawn_after)
    assert_same(graphed, eager)
    assert graph.problem is None
    # 84 steps: the first capture (2 warm-up + 5 checked) in chunk 2, then replays; a spawn
    # changes every tensor, so the graph is captured again.
    assert graph.captures == (1 if spawn_after is None else 2)
    assert backend.replays >= 8 + graph.captures  # one check replay per capture


def test_a_block_never_takes_the_last_step_of_a_lightning_chunk(tiny_config, tmp_path):
    """In train.py's path the chunk's last step goes through Lightning's optimizer wrapper."""
    from tdlm_lightning.run import build_run, execute

    runs = {}
    for name, graph in (("eager", None), ("graphed", GraphedSteps(4, EmulatedGraphBackend()))):
        run = build_run(tiny_config("t_max=2.0", "checkpoint.every_steps=0"), tmp_path / name)
        run.simulation.graphed_steps = graph
        run.machine.configure_optimizers = lambda simulation=run.simulation: simulation.make_optimizer(capturable=True)
        execute(run)
        runs[name] = run
    eager, graphed = runs["eager"], runs["graphed"]
    graph = graphed.simulation.graphed_steps
    assert graph.problem is None and graph.captures >= 1 and graph.backend.replays > graph.captures
    assert graphed.trainer.global_step == eager.trainer.global_step
    for p, q in zip(eager.machine.parameters(), graphed.machine.parameters()):
        assert torch.equal(p, q)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("spawn_after", [None, 1])
def test_a_real_cuda_graph_gives_the_eager_trajectory(spawn_after):
    """The same as the emulated test, with torch.cuda.CUDAGraph (runs where CUDA is present)."""
    eager = trajectory(*machine_and_optimizer(device="cuda"), spawn_after=spawn_after)
    graph = GraphedSteps(5)
    graphed = trajectory(*machine_and_optimizer(graph, device="cuda"), spawn_after=spawn_after)
    assert graph.problem is None, graph.problem
    assert_same(graphed, eager)


def test_train_py_wiring_on_a_machine_without_cuda(tiny_config, tmp_path):
    """trainer.cuda_graph_steps with accelerator=auto on a CPU: wired, then eager with one warning."""
    from tdlm_lightning.run import build_run, execute

    run = build_run(tiny_config("trainer.accelerator=auto", "trainer.cuda_graph_steps=5"), tmp_path / "auto")
    assert run.simulation.graphed_steps.steps == 5
    with pytest.warns(UserWarning, match="not capturable"):
        execute(run)
    assert run.simulation.md_step == run.simulation.total_steps and run.simulation.graphed_steps.captures == 0


class FailingBackend(EmulatedGraphBackend):
    def capture(self, run, generator):
        raise RuntimeError("operation not permitted when stream is capturing")


class WrongReplayBackend(EmulatedGraphBackend):
    """Replays the recorded steps, then nudges one velocity: what a broken graph would do."""

    def capture(self, run, generator):
        replay = super().capture(run, generator)
        velocity = next(iter(self.velocities))

        def wrong() -> None:
            replay()
            velocity.view(-1)[0] += 1e-3

        return wrong


class RaisingReplayBackend(EmulatedGraphBackend):
    """Replays the recorded steps (the state moves), then fails."""

    def capture(self, run, generator):
        replay = super().capture(run, generator)

        def failing() -> None:
            replay()
            raise RuntimeError("CUDA error: an illegal memory access was encountered")

        return failing


@pytest.mark.parametrize("backend, why", [(FailingBackend(), "capture failed"),
                                          (WrongReplayBackend(), "differs from the eager steps"),
                                          (RaisingReplayBackend(), "replay failed")])
def test_a_failed_capture_or_check_falls_back_to_the_eager_trajectory(backend, why):
    eager = trajectory(*machine_and_optimizer())
    graph = GraphedSteps(5, backend)
    simulation, optimizer = machine_and_optimizer(graph)
    backend.velocities = list(simulation.velocities())
    with pytest.warns(UserWarning, match=why):
        graphed = trajectory(simulation, optimizer)
    assert_same(graphed, eager)
    assert why in graph.problem and graph.captures == 1
    assert graph.block(simulation.step_program().key) == 0  # given up: no second capture


def test_no_memory_for_the_check_falls_back_to_the_eager_trajectory(monkeypatch):
    class NoMemory:
        def clone(self):
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB")

    program = Simulation.step_program

    def without_memory(simulation):
        made = program(simulation)
        made.tensors = [NoMemory()]
        return made

    monkeypatch.setattr(Simulation, "step_program", without_memory)
    eager = trajectory(*machine_and_optimizer())
    graph = GraphedSteps(5, EmulatedGraphBackend())
    with pytest.warns(UserWarning, match="no memory for the check"):
        graphed = trajectory(*machine_and_optimizer(graph))
    assert_same(graphed, eager)


def test_a_non_capturable_optimizer_is_refused_before_capture():
    graph = GraphedSteps(5, EmulatedGraphBackend())
    simulation, _ = machine_and_optimizer(graph)
    simulation.make_optimizer(capturable=False, generator=torch.Generator().manual_seed(5))
    with pytest.warns(UserWarning, match="not capturable"):
        simulation.advance(20)
    assert graph.captures == 0 and simulation.md_step == 20 and "not capturable" in graph.problem


def test_the_capturable_step_makes_no_host_read():
    """The emulation refuses host reads (a CUDA capture would): the capturable step has none."""
    x = torch.nn.Parameter(torch.zeros(70_000))
    x.grad = torch.zeros_like(x)
    optimizer = LangevinOptimizer([x], dt=0.1, temperature=1.0, friction=1.0, bounds=(-1.0, 1.0), capturable=True)
    optimizer.step()  # prepared outside the capture, as in GraphedSteps' warm-up
    replay = EmulatedGraphBackend().capture(optimizer.step, optimizer.generator)
    before = x.detach().clone()
    replay()
    assert not torch.equal(x, before)  # the replay moved the particles


def test_capturable_excludes_the_compiled_step():
    x = torch.nn.Parameter(torch.zeros(4))
    with pytest.raises(ValueError, match="capturable"):
        LangevinOptimizer([x], dt=0.1, temperature=1.0, friction=1.0, capturable=True, fused=True)
    optimizer = LangevinOptimizer([x], dt=0.1, temperature=1.0, friction=1.0, capturable=True)
    assert optimizer.capturable and not optimizer.fused and optimizer.capture_key() is not None
    assert LangevinOptimizer([x], dt=0.1, temperature=1.0, friction=1.0).capture_key() is None  # CPU default


def test_block_sizes():
    graph = GraphedSteps(7, EmulatedGraphBackend())
    assert graph.block(("any",)) == WARMUP_STEPS + 7  # capture, check and the checked steps
    with pytest.warns(UserWarning, match="not capturable"):
        assert graph.block(None) == 0
    assert graph.block(("any",)) == 0  # given up for good
    with pytest.raises(ValueError, match="steps must be an integer >= 1"):
        GraphedSteps(0)
