"""docs/configuration.md, rendered from the config schema (`tdlm_lightning.config.schema.SCHEMA`):
``python -m tdlm_lightning.config.page --out docs/configuration.md``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tdlm_lightning.config.schema import SCHEMA
from tdlm_lightning.config.trainer import SET_BY_THE_RUN


def schema_table() -> str:
    """The markdown table of every key (the body of docs/configuration.md)."""
    lines = ["| key | meaning | unit | allowed |", "|---|---|---|---|"]
    for key, spec in SCHEMA.items():
        allowed = " \\| ".join(spec.choices) if spec.choices else "true \\| false" if spec.base == "bool" \
            else spec.allowed
        if spec.nullable:
            allowed = f"null or {allowed}" if allowed else "null or a value"
        lines.append(f"| `{key}` | {spec.meaning} | {spec.unit} | {allowed} |")
    return "\n".join(lines)


DOC_INTRO = """# Configuration

Every key of the Hydra config in `tdlm_lightning/conf/`: its meaning, unit and allowed values.
A run checks every key against this table before any compute and stops with a one-line error
naming the key; an unknown key suggests the nearest valid one. Set a key on the command line
(`python train.py dynamics.temperature=1e-4`, or `tdlm-train ...` where the package is
installed), through a config group (`data=torchvision`, `trainer=gpu`) or an experiment preset
(`experiment=fig2_training`); the defaults are in `tdlm_lightning/conf/config.yaml` and the
files of its groups. Times are MD time t = step * dt; a time marked "whole steps" must be a
whole number of steps of `dynamics.dt`.

This page is generated from `tdlm_lightning.config.schema.SCHEMA` by
`python -m tdlm_lightning.config.page --out docs/configuration.md`; a test fails when the two differ.
"""

TRAINER_INTRO = """## Other Trainer arguments

Besides the `trainer.*` keys above, any argument of `lightning.Trainer` passes through as it
is, added to the config with a `+` (`+trainer.log_every_n_steps=10`); Lightning checks its value.
A name `lightning.Trainer` does not take is refused with the nearest one, and so are the
arguments a run sets itself:
"""


def trainer_table() -> str:
    """The markdown table of the `lightning.Trainer` arguments a run sets itself, and why."""
    lines = ["| argument | why the run sets it |", "|---|---|"]
    lines += [f"| `{name}` | {reason} |" for name, reason in SET_BY_THE_RUN.items()]
    return "\n".join(lines)


def configuration_markdown() -> str:
    """docs/configuration.md: a short introduction, the key table and the Trainer arguments."""
    return f"{DOC_INTRO}\n{schema_table()}\n\n{TRAINER_INTRO}\n{trainer_table()}\n"


def main(argv: list[str] | None = None) -> int:
    """Print the configuration page, or write it to --out."""
    parser = argparse.ArgumentParser(prog="python -m tdlm_lightning.config.page", description=main.__doc__)
    parser.add_argument("--out", default=None, help="file to write (default: print to stdout)")
    args = parser.parse_args(argv)
    text = configuration_markdown()
    if args.out is None:
        sys.stdout.write(text)
    else:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
