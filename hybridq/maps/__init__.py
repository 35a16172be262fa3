"""Maps: the `Scenario` record (grid, start, goal, movers, regions), its loaders, and the shipped
maps (`*.map`, `movingai/`). The bottom layer: imports nothing else from hybridq."""
