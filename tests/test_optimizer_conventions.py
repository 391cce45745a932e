"""LangevinOptimizer against torch.optim's generic conventions, for every configuration it offers.

In the manner of torch's generic optimizer tests (state_dict determinism and reload, deepcopy
and pickle, empty groups, the six hooks, foreach vs for-loop vs fused agreement, the meta
device, dtype casting on load), each run over `CONFIGS`: both schemes, with and without walls,
both noise streams, capturable or not, both initial velocities, in float32 and float64.

torch's tests that do not apply, and why: those of ``lr`` (a tensor lr, LR schedulers, "goes
the right direction"): the step has no learning rate, its time step ``dt`` is a physical
quantity, and it samples exp(-E/kT) rather than descends; ``maximize`` and ``differentiable``:
not offered; half precision, AMP's grad scaling and complex parameters: refused (float32/64 real
parameters only, tested below); several devices: one generator makes the noise, so the
parameters share one device (tested below).
"""

from __future__ import annotations

import copy
import io
import pickle
import weakref

import lightning as L
import pytest
import torch

from conftest import needs_native
from tdlm_lightning.md import LangevinOptimizer

DTYPES = (torch.float32, torch.float64)
CONFIGS = [
    dict(scheme=scheme, bounds=bounds, noise=noise, capturable=capturable, init_velocity=init)
    for scheme in ("baoa", "paper")
    for bounds, init in ((None, "maxwell"), ((-1.0, 1.0), "zero"))
    for noise, capturable in (("philox", False), ("torch", False), ("torch", True))
]
IDS = [f"{c['scheme']}-{'walls' if c['bounds'] else 'free'}-{c['noise']}{'-capturable' if c['capturable'] else ''}"
       for c in CONFIGS]
IMPLEMENTATIONS = {"forloop": dict(foreach=False, fused=False), "foreach": dict(foreach=True),
                   "fused": dict(fused=True)}


def make(config: dict, dtype: torch.dtype, seed: int = 0, device: str = "cpu", **flags):
    """Two param groups over three parameters inside (-1, 1), and the optimizer over them."""
    torch.manual_seed(seed)
    params = [torch.nn.Parameter((torch.rand(shape, dtype=dtype) * 1.8 - 0.9).to(device))
              for shape in ((3, 4), (5,), (2, 2))]
    groups = [{"params": params[:2]}, {"params": params[2:], "mass": 2.0, "friction": 0.5}]
    optimizer = LangevinOptimizer(groups, dt=0.05, temperature=0.3, friction=1.0, **config, **flags)
    return optimizer, params


def advance(optimizer: LangevinOptimizer, params: list[torch.Tensor], n: int) -> None:
    """n steps in the potential sum (p - 0.2)^2 per entry, its gradient set as any backward() would."""
    for _ in range(n):
        for p in params:
            p.grad = 2.0 * (p.detach() - 0.2)
        optimizer.step()


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b))


def equal(a, b) -> bool:
    """Structural equality of two states: the same keys and values, tensors equal bit for bit."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(equal(x, y) for x, y in zip(a, b))
    return a == b


def velocities(optimizer: LangevinOptimizer, params: list[torch.Tensor]) -> list[torch.Tensor]:
    return [optimizer.state[p]["velocity"] for p in params]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("config", CONFIGS, ids=IDS)
def test_state_dict_is_deterministic_and_a_reload_continues_bit_for_bit(config, dtype):
    first, p1 = make(config, dtype)
    twin, p2 = make(config, dtype)
    assert equal(first.state_dict(), twin.state_dict())  # equal, not identical, params
    advance(first, p1, 5)
    saved = copy.deepcopy(first.state_dict())
    buffer = io.BytesIO()
    torch.save(first.state_dict(), buffer)  # as a checkpoint goes: plain values and tensors
    other, p3 = make(config, dtype, seed=7)
    with torch.no_grad():
        for p, q in zip(p3, p1):
            p.copy_(q)
    buffer.seek(0)
    reloaded = torch.load(buffer, weights_only=True)
    other.load_state_dict(reloaded)
    assert equal(other.state_dict(), first.state_dict())
    advance(first, p1, 5)
    advance(other, p3, 5)
    assert same(p1, p3) and same(velocities(first, p1), velocities(other, p3))
    assert other.noise_stream == first.noise_stream == config["noise"]
    assert equal(saved, reloaded)  # loading left the state it was given alone


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("config", CONFIGS, ids=IDS)
def test_deepcopy_and_pickle_give_an_optimizer_that_continues_bit_for_bit(config, dtype):
    optimizer, params = make(config, dtype)
    advance(optimizer, params, 3)
    copied_params, copied = copy.deepcopy((params, optimizer))
    pickled_params, pickled = pickle.loads(pickle.dumps((params, optimizer)))
    public = {k for k in vars(optimizer) if not k.startswith("_")}
    assert public == {k for k in vars(copied) if not k.startswith("_")} == {k for k in vars(pickled)
                                                                           if not k.startswith("_")}
    assert (copied.capturable, copied.fused, copied.noise_stream) == (optimizer.capturable, optimizer.fused,
                                                                      optimizer.noise_stream)
    for opt, ps in ((optimizer, params), (copied, copied_params), (pickled, pickled_params)):
        advance(opt, ps, 4)
    assert same(params, copied_params) and same(params, pickled_params)
    assert same(velocities(optimizer, params), velocities(pickled, pickled_params))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("config", CONFIGS, ids=IDS)
def test_foreach_forloop_and_fused_steps_agree_bit_for_bit(config, dtype):
    """The flags choose how a step is computed: the same stream, the same first draws, the same bits."""
    runs = {}
    for name, flags in IMPLEMENTATIONS.items():
        if name == "fused" and (config["capturable"] or needs_native.args[0]):
            continue  # a capturable CPU step excludes the compiled one; so does a CPU without the kernels
        optimizer, params = make(config, dtype, **flags)
        assert optimizer.fused == (name == "fused")
        advance(optimizer, params, 6)
        runs[name] = (optimizer.noise_stream, params, velocities(optimizer, params))
    reference = runs.pop("forloop")
    for stream, params, vs in runs.values():
        assert stream == reference[0] and same(params, reference[1]) and same(vs, reference[2])


@pytest.mark.parametrize("config", CONFIGS, ids=IDS)
def test_an_empty_group_is_kept_and_its_step_does_nothing(config):
    empty = LangevinOptimizer([{"params": []}], dt=0.05, temperature=0.3, friction=1.0, **config)
    empty.step()
    assert empty.state_dict()["state"] == {} and float(empty.kinetic_energy()) == 0.0
    plain, p1 = make(config, torch.float64)
    with_empty, p2 = make(config, torch.float64)
    with_empty.add_param_group({"params": []})
    advance(plain, p1, 4)
    advance(with_empty, p2, 4)
    assert same(p1, p2)
    late, p3 = make(config, torch.float64)  # groups arrive after construction: the first brings the state
    torch.manual_seed(0)
    grown = LangevinOptimizer([{"params": []}], dt=0.05, temperature=0.3, friction=1.0, **config)
    grown.add_param_group({"params": p3[:2]})
    assert grown.noise_stream == config["noise"] and set(grown.state) == set(p3[:2])


@pytest.mark.parametrize("config", CONFIGS, ids=IDS)
def test_each_hook_runs_in_its_place_and_sees_the_generator_and_stream(config):
    optimizer, params = make(config, torch.float64)
    seen: list[str] = []
    optimizer.register_step_pre_hook(lambda opt, args, kwargs: seen.append("step pre"))
    optimizer.register_step_post_hook(lambda opt, args, kwargs: seen.append("step post"))
    optimizer.register_state_dict_pre_hook(lambda opt: seen.append("state_dict pre"))
    optimizer.register_state_dict_post_hook(lambda opt, sd: seen.append(f"post {sorted(sd)}"))
    optimizer.register_state_dict_post_hook(lambda opt, sd: seen.append("prepended post"), prepend=True)
    advance(optimizer, params, 1)
    saved = optimizer.state_dict()
    assert seen == ["step pre", "step post", "state_dict pre", "prepended post",
                    "post ['generator', 'noise_stream', 'param_groups', 'state']"]
    assert set(saved) == {"generator", "noise_stream", "param_groups", "state"}

    fresh, _ = make(config, torch.float64, seed=3)
    restored: list[bool] = []
    fresh.register_load_state_dict_pre_hook(lambda opt, sd: restored.append("generator" in sd and "noise_stream" in sd))
    fresh.register_load_state_dict_post_hook(
        lambda opt: restored.append(torch.equal(opt.generator.get_state(), saved["generator"])
                                    and opt.state_dict()["noise_stream"] == saved["noise_stream"]))
    fresh.load_state_dict(saved)
    assert restored == [True, True]  # the pre-hook sees the entries, the post-hook the restored stream


@pytest.mark.parametrize("config", CONFIGS, ids=IDS)
def test_a_state_made_on_the_meta_device_continues_as_one_made_on_the_cpu(config):
    """Deferred initialisation: build on meta, swap in real tensors, then the first step makes the state."""
    reference, real = make(config, torch.float64)
    torch.manual_seed(0)
    values = [torch.rand(p.shape, dtype=torch.float64) * 1.8 - 0.9 for p in real]  # the draws `make` takes
    assert same(values, real)
    meta = [torch.nn.Parameter(torch.empty_like(v, device="meta")) for v in values]
    deferred = LangevinOptimizer([{"params": meta[:2]}, {"params": meta[2:], "mass": 2.0, "friction": 0.5}],
                                 dt=0.05, temperature=0.3, friction=1.0, **config)
    assert len(deferred.state) == 0 and deferred.generator is None
    early = deferred.state_dict()  # made before the state exists: it carries the seed
    with pytest.raises(RuntimeError, match="meta device"):
        deferred.step()
    for p, v in zip(meta, values):
        torch.utils.swap_tensors(p, torch.nn.Parameter(v.clone()))
    later, loaded = make(config, torch.float64, seed=9)
    with torch.no_grad():
        for p, v in zip(loaded, values):
            p.copy_(v)
    later.load_state_dict(early)  # takes the seed: its state is made again from it
    advance(reference, real, 5)
    advance(deferred, meta, 5)
    advance(later, loaded, 5)
    assert same(real, meta) and same(real, loaded)
    assert same(velocities(reference, real), velocities(deferred, meta))


def test_sparse_and_half_precision_gradients_and_mixed_devices_are_refused():
    optimizer, params = make(CONFIGS[0], torch.float64)
    for p in params:
        p.grad = torch.zeros_like(p)
    params[1].grad = torch.zeros_like(params[1]).to_sparse()
    with pytest.raises(ValueError, match="parameter 1 has a sparse gradient"):
        optimizer.step()
    for dtype in (torch.float16, torch.bfloat16, torch.complex64):
        with pytest.raises(ValueError, match=f"float32 or float64.*{str(dtype).split('.')[1]}"):
            LangevinOptimizer([torch.nn.Parameter(torch.zeros(2, dtype=dtype))], dt=0.1, temperature=1.0, friction=1.0)
    with pytest.raises(ValueError, match="one device"):
        LangevinOptimizer([torch.nn.Parameter(torch.zeros(2)), torch.nn.Parameter(torch.zeros(2, device="meta"))],
                          dt=0.1, temperature=1.0, friction=1.0)


def test_foreach_alone_implies_the_unfused_step():
    optimizer, params = make(CONFIGS[0], torch.float32, foreach=True)
    advance(optimizer, params, 2)
    assert not optimizer.fused
    with pytest.raises(ValueError, match="exclude each other"):
        make(CONFIGS[0], torch.float32, foreach=True, fused=True)


def test_zero_grad_to_none_lets_go_of_the_old_gradients():
    optimizer, params = make(CONFIGS[0], torch.float64)
    advance(optimizer, params, 1)
    old = weakref.ref(params[0].grad)
    optimizer.zero_grad(set_to_none=True)
    assert old() is None and all(p.grad is None for p in params)
    optimizer.step()  # no gradient: every parameter frozen


def test_a_state_loads_into_parameters_of_the_other_dtype():
    source, p64 = make(CONFIGS[0], torch.float64)
    advance(source, p64, 3)
    target, p32 = make(CONFIGS[0], torch.float32)
    target.load_state_dict(source.state_dict())
    assert all(target.state[p]["velocity"].dtype == torch.float32 for p in p32)
    assert all(torch.equal(target.state[p]["velocity"], source.state[q]["velocity"].float()) for p, q in zip(p32, p64))
    advance(target, p32, 2)


class _Sampler(L.LightningModule):
    """A linear model whose squared error is the energy, integrated with clipped gradients."""

    def __init__(self) -> None:
        super().__init__()
        self.net = torch.nn.Linear(3, 1)

    def training_step(self, batch, batch_idx):
        x, y = batch
        return ((self.net(x) - y) ** 2).sum()

    def configure_optimizers(self):
        return LangevinOptimizer(self.parameters(), dt=0.05, temperature=1e-3, friction=1.0, bounds=(-1.0, 1.0))


def _fit(root, steps: int, ckpt_path=None) -> _Sampler:
    L.seed_everything(3, verbose=False)
    x = torch.linspace(-1, 1, 24).reshape(8, 3)
    batches = [(x, x.sum(1, keepdim=True) * 0.3)] * steps
    model = _Sampler()
    checkpoint = L.pytorch.callbacks.ModelCheckpoint(dirpath=root, every_n_train_steps=5, save_top_k=-1)
    trainer = L.Trainer(max_steps=steps, gradient_clip_val=0.5, callbacks=[checkpoint], logger=False,
                        enable_progress_bar=False, enable_model_summary=False, accelerator="cpu")
    trainer.fit(model, torch.utils.data.DataLoader(batches, batch_size=None), ckpt_path=ckpt_path)
    return model


@pytest.mark.filterwarnings("ignore::UserWarning")  # Lightning's num_workers hints
def test_a_lightning_run_with_gradient_clipping_resumes_from_model_checkpoint_bit_for_bit(tmp_path):
    whole = _fit(tmp_path / "whole", 20)
    _fit(tmp_path / "cut", 10)
    resumed = _fit(tmp_path / "resumed", 20, ckpt_path=tmp_path / "cut" / "epoch=0-step=10.ckpt")
    assert same(list(whole.parameters()), list(resumed.parameters()))
