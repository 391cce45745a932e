"""Every bad config value fails before any compute, with a message naming the key."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from conftest import compose
from tdlm_lightning.config.page import configuration_markdown, main
from tdlm_lightning.config.schema import SCHEMA, ConfigError, check_key
from tdlm_lightning.config.settings import RunSettings
from tdlm_lightning.config.trainer import SET_BY_THE_RUN, trainer_arguments
from tdlm_lightning.config.validate import check_override_keys
from tdlm_lightning.data.scenarios import DataSpec
from tdlm_lightning.run import build_run, prepare_config
from tdlm_lightning.train import CONF_DIR

ROOT = Path(__file__).resolve().parents[1]
CONF = CONF_DIR

BAD = [
    ("dynamics.temperature=-1e-5", "dynamics.temperature"),
    ("dynamics.dt=0", "dynamics.dt"),
    ("dynamics.friction=-0.1", "dynamics.friction"),
    ("machine.width=0", "machine.width"),
    ("machine.depth=1", "machine.depth"),
    ("data.n_train=0", "data.n_train"),
    ("data.n_test=0", "data.n_test"),  # the test accuracy A(t) needs a test image
    ("data.source=emnist", "data.source"),
    ("data.digits=[0,10]", "data.digits"),
    ("machine.dtype=float16", "machine.dtype"),
    ("dynamics.scheme=verlet", "dynamics.scheme"),
    ("observe.points_per_decade=0.5", "observe.points_per_decade"),
    ("t_max=0.005", "t_max"),  # half a step of dt = 1e-2
    ("replicas.t_w=1000", "replicas.t_w"),  # beyond t_max
    ("replicas.n_replicas=3", "replicas.t_w"),  # replicas need a waiting time
    ("data.digits=[3,3]", "data.digits"),
    ("machine.n_output=3", "machine.n_output"),
    ("+machine.widht=3", "machine.widht"),
    ("data.source=torchvision", "data.root"),
    ("guard.window=-1", "guard.window"),
    ("checkpoint.every_steps=-5", "checkpoint.every_steps"),
    ("alpha=1e9", "alpha"),  # N = M / alpha < 1
    ("ln_alpha=9", "ln_alpha"),  # N = 20 / e^9 < 1
    ("machine.width=1000000", "machine.width"),  # the state would not fit in memory
    ("seed=1.5", "seed"),
    ("trainer.cuda_graph_steps=50", "trainer.cuda_graph_steps"),  # on CPU
    ("trainer.cuda_graph_steps=-1", "trainer.cuda_graph_steps"),
    ("machine.backend=cuda", "machine.backend"),
    ("machine.forces=numeric", "machine.forces"),
    ("+trainer.max_steps=5", "trainer.max_steps"),  # the run ends at t_max
    ("+trainer.log_every_n_step=5", "trainer.log_every_n_step"),  # not a lightning.Trainer argument
    *([("trainer.accelerator=gpu", "trainer.accelerator")] if not torch.cuda.is_available() else []),
]


@pytest.mark.parametrize("override,key", BAD, ids=[b[0] for b in BAD])
def test_bad_value_names_its_key(tiny_config, override, key, tmp_path):
    cfg = tiny_config(override)
    with pytest.raises(ConfigError) as error:
        build_run(cfg, tmp_path / "run")
    assert error.value.key == key
    assert f"'{key}'" in str(error.value)
    assert not (tmp_path / "run").exists()  # nothing was written


def test_paper_scheme_friction_limits_and_both_ratio_forms(tiny_config):
    cfg = tiny_config("dynamics.scheme=paper", "dynamics.friction=2.0")
    with pytest.raises(ConfigError, match="dynamics.friction.*sqrt"):
        prepare_config(cfg)
    cfg = tiny_config("dynamics.scheme=paper", "dynamics.friction=1.5", "dynamics.mass=0.005")
    with pytest.raises(ConfigError, match="dynamics.friction.*friction\\*dt/mass must be < 2"):
        prepare_config(cfg)
    with pytest.raises(ConfigError, match="not both"):
        prepare_config(tiny_config("alpha=5", "ln_alpha=1.6"))


def test_native_backend_needs_a_cpu_accelerator(tiny_config):
    with pytest.raises(ConfigError, match="'machine.backend': native runs the compiled CPU kernels"):
        prepare_config(tiny_config("machine.backend=native", "trainer=gpu"))
    prepare_config(tiny_config("machine.backend=native"))
    assert tiny_config().machine.backend == "auto"


def test_times_are_converted_to_md_steps_once(tiny_config):
    steps = prepare_config(tiny_config("t_max=1.5", "replicas.n_replicas=2", "replicas.t_w=0.5",
                                       "observe.t_w_auto=[0.2,0.5]", "observe.overlap_times=[0,0.3]")).steps
    assert (steps.total, steps.spawn_t_w, steps.spawn, steps.overlaps) == (150, 0.5, 50, (50, 80))
    assert list(steps.waiting.items()) == [(0.2, 20), (0.5, 50)]
    default = prepare_config(tiny_config("replicas.n_replicas=2", "replicas.t_w=0.3")).steps
    assert default.overlaps == (100,)  # t* only
    alone = prepare_config(tiny_config("replicas.t_w=0.3")).steps  # a snapshot for c, C without a spawn
    assert (alone.spawn, alone.waiting, alone.overlaps) == (None, {0.3: 30}, ())


@pytest.mark.parametrize("form,value,fix,expected", [
    ("alpha", 5.0, "M", {"machine.width": 4}),  # M = 20 -> N = 20 / 5
    ("ln_alpha", math.log(20 / 3), "M", {"machine.width": 3}),
    ("alpha", 2.6, "N", {"data.n_train": 10}),  # N = 4 -> M = 10.4, rounded
])
def test_storage_ratio_derives_n_or_m(tiny_config, form, value, fix, expected):
    cfg = tiny_config(f"{form}={value}", f"fix={fix}")
    info = prepare_config(cfg).storage_ratio
    for key, number in expected.items():
        section, name = key.split(".")
        assert cfg[section][name] == number
    assert info["derived_key"] == next(iter(expected))


def _leaf_fields(cls: type, prefix: str = ""):
    """The dotted names of a settings class's fields, down to the schema's keys."""
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        key = prefix + field.name
        if dataclasses.is_dataclass(hints[field.name]) and any(k.startswith(key + ".") for k in SCHEMA):
            yield from _leaf_fields(hints[field.name], key + ".")
        else:
            yield key


def test_settings_hold_every_schema_key_once_as_plain_typed_values(tiny_config):
    assert sorted(_leaf_fields(RunSettings)) == sorted([*SCHEMA, "steps", "storage_ratio", "trainer.options"])
    settings = prepare_config(tiny_config("data.digits=[3,8]", "observe.t_w_auto=[0.2]", "alpha=5"))
    assert isinstance(settings.data, DataSpec) and settings.data.digits == (3, 8)
    assert settings.observe.t_w_auto == (0.2,) and settings.observe.overlap_times is None
    assert (settings.machine.width, settings.machine.n_input, settings.machine.n_output) == (4, 784, 2)  # derived
    assert settings.dynamics.schedule.kind == "quench" and settings.trainer.options == {}
    values = [getattr(section, f.name) for section in (settings.data, settings.machine, settings.dynamics,
                                                       settings.replicas, settings.observe, settings.trainer)
              for f in dataclasses.fields(section)]
    assert not any(OmegaConf.is_config(v) for v in values)


def test_any_other_lightning_trainer_argument_passes_through(tiny_config, tmp_path):
    run = build_run(tiny_config("+trainer.log_every_n_steps=7"), tmp_path / "run")
    run.lock.release()
    assert run.trainer.log_every_n_steps == 7


def test_trainer_arguments_the_run_sets_are_refused_with_the_reason():
    with pytest.raises(ConfigError, match="'trainer.callbacks': set by the run itself: the run's observers"):
        check_override_keys(["+trainer.callbacks=[]"], set())
    with pytest.raises(ConfigError, match="did you mean 'trainer.precision'"):
        check_override_keys(["+trainer.precison=64"], set())
    check_override_keys(["+trainer.precision=64", "trainer.devices=1"], set())
    assert set(SET_BY_THE_RUN) <= trainer_arguments()  # each one a real lightning.Trainer argument


def test_unknown_command_line_key_suggests_the_nearest():
    with pytest.raises(ConfigError, match="did you mean 'machine.width'"):
        check_override_keys(["machine.widht=3"], {"data", "machine"})
    check_override_keys(["data=torchvision", "hydra.run.dir=x", "-m", "alpha=3"], {"data", "machine"})
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "dynamics.tempreature=1"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    assert "did you mean 'dynamics.temperature'" in result.stderr


def test_a_bad_value_on_the_command_line_prints_one_line_naming_the_key(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "dynamics.dt=-1", f"hydra.run.dir={tmp_path}"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    assert "error: config key 'dynamics.dt': must be > 0, got -1.0" in result.stderr
    assert "Traceback" not in result.stderr


def test_configuration_page_is_generated_from_the_schema(tmp_path, capsys):
    page = configuration_markdown()
    assert all(f"| `{key}` |" in page for key in SCHEMA)
    committed = (ROOT / "docs" / "configuration.md").read_text()
    assert committed == page, "docs/configuration.md is stale: python -m tdlm_lightning.config.page --out docs/configuration.md"
    assert main(["--out", str(tmp_path / "page.md")]) == 0
    assert (tmp_path / "page.md").read_text() == page
    assert main([]) == 0
    assert capsys.readouterr().out == page


def _yaml_leaves(node: dict, prefix: str = ""):
    for key, value in node.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and dotted not in SCHEMA:
            yield from _yaml_leaves(value, dotted + ".")
        else:
            yield dotted, value


CONF_FILES = sorted(p.relative_to(CONF) for p in CONF.rglob("*.yaml") if p.relative_to(CONF).parts[0] != "hydra")


@pytest.mark.parametrize("path", CONF_FILES, ids=str)
def test_every_conf_file_sets_schema_keys_to_allowed_values(path):
    """Group files hold keys of their group; experiment presets and config.yaml hold full keys."""
    raw = OmegaConf.to_container(OmegaConf.load(CONF / path), resolve=False)
    raw = {k: v for k, v in raw.items() if k not in ("defaults", "hydra")}
    group = path.parts[0] if len(path.parts) > 1 and path.parts[0] != "experiment" else None
    for key, value in _yaml_leaves(raw, f"{group}." if group else ""):
        if isinstance(value, str) and "${" in value:  # an interpolation, resolved when composed
            assert key in SCHEMA, key
        else:
            check_key(key, value)


GROUP_OPTIONS = sorted(f"{p.parent.name}={p.stem}" for p in CONF.glob("*/*.yaml"))


@pytest.mark.parametrize("option", GROUP_OPTIONS)
def test_every_group_option_composes_to_exactly_the_schema(option):
    cfg = compose([option])
    prepare_config(cfg)  # every schema key present, no other key, every value allowed
    keys = {k for k, _ in _yaml_leaves(OmegaConf.to_container(cfg, resolve=True))}
    assert keys == set(SCHEMA)
