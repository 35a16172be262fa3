"""`python -m hybridq.animate`: see `hybridq.records.animation`."""

from hybridq.records.animation import main

if __name__ == "__main__":
    raise SystemExit(main())
