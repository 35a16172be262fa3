"""hybridq's Hydra configs, installed as the package `hybridq.conf` (see pyproject.toml)."""

from pathlib import Path

# Found through the package, not through the checkout, so an installed hybridq finds its configs.
CONF_DIR = Path(__file__).resolve().parent
