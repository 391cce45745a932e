"""The compiled kernels' sources ship with the package: a build reads each kernel's .c file and
every local header it includes, and an installed (not editable) package has only the files its
package data names."""

from __future__ import annotations

import fnmatch
import tomllib
from pathlib import Path

from tdlm_lightning import native

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "tdlm_lightning"


def files_a_build_reads(source: Path) -> set[Path]:
    """source and the local headers it includes, recursively (as native.py keys its builds)."""
    seen, pending = set(), [source]
    while pending:
        path = pending.pop().resolve()
        if path not in seen:
            seen.add(path)
            pending.extend(path.parent / name for name in native.LOCAL_INCLUDE.findall(path.read_text()))
    return seen


def test_every_file_a_kernel_build_reads_is_package_data():
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    sources = sorted(PACKAGE.rglob("*.c"))
    assert len(sources) >= 5  # force tail, fused step, philox, marked pixels, upper layers
    needed = set().union(*map(files_a_build_reads, sources))
    assert any(path.suffix == ".h" for path in needed)
    for path in needed:
        package = ".".join(path.parent.relative_to(ROOT).parts)
        patterns = package_data.get(package, [])
        assert any(fnmatch.fnmatch(path.name, pattern) for pattern in patterns), \
            f"{path.relative_to(ROOT)} is read by a kernel build but not in package-data[{package!r}] = {patterns}"
