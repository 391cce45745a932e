"""The package installs what a run needs: its Hydra configs as package data and the `tdlm-train`
command, which composes them from any directory."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

from tdlm_lightning.train import CONF_DIR

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_config_file_is_package_data():
    package = CONF_DIR.parent
    shipped = {path for pattern in PYPROJECT["tool"]["setuptools"]["package-data"]["tdlm_lightning"]
               for path in package.glob(pattern)}
    configs = set(CONF_DIR.rglob("*.yaml"))
    assert len(configs) > 40 and configs <= shipped


def test_the_console_script_composes_the_packaged_configs_from_another_directory(tmp_path):
    """The command's entry point, run where no conf/ is: the config it composes is the package's,
    so a bad value is named as from the checkout."""
    module, function = PYPROJECT["project"]["scripts"]["tdlm-train"].split(":")
    command = f"import sys; from {module} import {function}; sys.argv[0] = 'tdlm-train'; {function}()"
    result = subprocess.run([sys.executable, "-c", command, "experiment=smoke", "dynamics.dt=-1",
                             f"hydra.run.dir={tmp_path / 'run'}"], cwd=tmp_path, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode != 0
    assert "error: config key 'dynamics.dt': must be > 0, got -1.0" in result.stderr, result.stderr[-2000:]
    assert not (tmp_path / "conf").exists() and not (tmp_path / "outputs").exists()
