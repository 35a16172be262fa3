"""hybridq: batched tabular Q-learning guided by A* on grid worlds."""

__version__ = "0.1.0"
