"""`python -m tether_recorder`: record one robot's stack to MCAP until stopped."""

from __future__ import annotations

import sys

from tether_recorder.cli import main

if __name__ == "__main__":
    sys.exit(main())
