"""Entry point of ``python -m link``."""

import sys

from link.cli import main

sys.exit(main())
