"""`python -m minidetra ...`: see `minidetra.cli` for the commands."""
from minidetra.cli import main

if __name__ == "__main__":        # guard needed: generate-data --workers > 1 starts worker processes
    raise SystemExit(main())
