"""`python -m hybridq.plot`: see `hybridq.records.plots`."""

from hybridq.records.plots import main

if __name__ == "__main__":
    raise SystemExit(main())
