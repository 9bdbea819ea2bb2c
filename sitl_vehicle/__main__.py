"""``python -m sitl_vehicle``: run the simulated vehicle."""

from __future__ import annotations

import sys

from sitl_vehicle.cli import main

if __name__ == "__main__":
    sys.exit(main())
