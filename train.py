"""Train a thermal deep learning machine: `python train.py [-m] key=value ...` (see README); the
same app as the installed `tdlm-train` command (`tdlm_lightning.train`)."""

from tdlm_lightning.train import cli

if __name__ == "__main__":
    cli()
