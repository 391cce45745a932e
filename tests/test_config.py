"""Every bad config value fails before any compute, with a message naming the key."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tdlm_lightning.config import SCHEMA, ConfigError, check_override_keys, schema_table
from tdlm_lightning.run import build_run, prepare_config

ROOT = Path(__file__).resolve().parents[1]

BAD = [
    ("dynamics.temperature=-1e-5", "dynamics.temperature"),
    ("dynamics.dt=0", "dynamics.dt"),
    ("dynamics.friction=-0.1", "dynamics.friction"),
    ("machine.width=0", "machine.width"),
    ("machine.depth=1", "machine.depth"),
    ("data.n_train=0", "data.n_train"),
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


def test_paper_scheme_friction_limit_and_both_ratio_forms(tiny_config):
    cfg = tiny_config("dynamics.scheme=paper", "dynamics.friction=2.0")
    with pytest.raises(ConfigError, match="dynamics.friction.*sqrt"):
        prepare_config(cfg)
    with pytest.raises(ConfigError, match="not both"):
        prepare_config(tiny_config("alpha=5", "ln_alpha=1.6"))


@pytest.mark.parametrize("form,value,fix,expected", [
    ("alpha", 5.0, "M", {"machine.width": 4}),  # M = 20 -> N = 20 / 5
    ("ln_alpha", math.log(20 / 3), "M", {"machine.width": 3}),
    ("alpha", 2.6, "N", {"data.n_train": 10}),  # N = 4 -> M = 10.4, rounded
])
def test_storage_ratio_derives_n_or_m(tiny_config, form, value, fix, expected):
    cfg = tiny_config(f"{form}={value}", f"fix={fix}")
    info = prepare_config(cfg)
    for key, number in expected.items():
        section, name = key.split(".")
        assert cfg[section][name] == number
    assert info["derived_key"] == next(iter(expected))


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
    assert "error: config key 'dynamics.dt': must be > 0, got -1" in result.stderr
    assert "Traceback" not in result.stderr


def test_schema_table_lists_every_key():
    table = schema_table()
    assert all(f"`{key}`" in table for key in SCHEMA)
    readme = (ROOT / "README.md").read_text()
    assert table in readme, "README's key table is stale: paste tdlm_lightning.config.schema_table() into it"
