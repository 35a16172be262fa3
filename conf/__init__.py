"""hybridq's Hydra configs, installed as the package `hybridq.conf` (see pyproject.toml)."""
