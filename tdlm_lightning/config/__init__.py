"""The run's config: its one schema (`schema`), the docs page rendered from it (`page`).

`ConfigError` is what a bad value raises, naming the key.
"""

from tdlm_lightning.config.schema import ConfigError

__all__ = ["ConfigError"]
