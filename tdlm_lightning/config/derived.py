"""Keys a config derives from others: N or M from alpha / ln_alpha, N_0 and N_L from the data.

Both work on the checked values of `config.validate` (dotted key -> value) and set the derived
keys there; `validate` writes them back into the composed config, so run.json records them.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from tdlm_lightning.config.schema import ConfigError
from tdlm_lightning.data.scenarios import MNIST_LABELS, MNIST_PIXELS

log = logging.getLogger(__name__)


def resolve_storage_ratio(values: dict[str, Any]) -> dict[str, Any]:
    """Derive N (fix=M) or M (fix=N) from alpha or ln_alpha; returns what was done ({} for neither).

    Non-integer results are rounded to the nearest integer and the rounding is logged, since
    Table S1's ln alpha values are themselves rounded (ln(2000/10) = 5.298 is listed as 5.3).
    """
    if values["alpha"] is not None and values["ln_alpha"] is not None:
        raise ConfigError("alpha", "give alpha or ln_alpha, not both")
    given = "alpha" if values["alpha"] is not None else "ln_alpha" if values["ln_alpha"] is not None else None
    if given is None:
        return {}
    value, fix = float(values[given]), values["fix"]
    alpha = value if given == "alpha" else math.exp(value)
    if fix == "M":
        derived_key, exact = "machine.width", values["data.n_train"] / alpha
    else:
        derived_key, exact = "data.n_train", values["machine.width"] * alpha
    rounded = int(round(exact))
    if rounded < 1:
        raise ConfigError(given, f"{given}={value} with {fix} fixed gives {derived_key}={exact:.4g} < 1")
    values[derived_key] = rounded
    m, n = values["data.n_train"], values["machine.width"]
    info = {"given": given, "value": value, "derived_key": derived_key, "exact": exact, "rounded": rounded,
            "alpha": m / n, "ln_alpha": math.log(m / n)}
    log.info("%s=%s with %s fixed: %s = %.4g rounded to %d (actual alpha = %.4g, ln alpha = %.4f)",
             given, value, fix, derived_key, exact, rounded, info["alpha"], info["ln_alpha"])
    return info


def resolve_boundary_widths(values: dict[str, Any]) -> dict[str, int]:
    """Check `data.kind` against `data.inputs` and set N_0, N_L where they are null; returns the
    widths set.

    MNIST inputs have N_0 = 784 and the MNIST digit labels N_L = 2; random inputs and random or
    teacher labels default to the hidden width N (all widths equal, as in the theory). Raises
    ConfigError naming the key of a combination that cannot be.
    """
    kind, inputs = values["data.kind"], values["data.inputs"]
    if kind != "teacher" and inputs != kind:
        raise ConfigError("data.inputs", f"data.kind={kind} draws its own inputs: must be {kind}, got {inputs}")
    wanted = {"machine.n_input": MNIST_PIXELS if inputs == "mnist" else None,
              "machine.n_output": MNIST_LABELS if kind == "mnist" else None}
    set_now = {}
    for key, fixed in wanted.items():
        value = values[key]
        if value is None:
            set_now[key] = values["machine.width"] if fixed is None else fixed
        elif fixed is not None and value != fixed:
            source = "MNIST images" if key == "machine.n_input" else "the MNIST digit labels"
            raise ConfigError(key, f"must be {fixed} with {source} (data.kind={kind}, data.inputs={inputs}), "
                                   f"got {value}")
    values.update(set_now)
    return set_now
