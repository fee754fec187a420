"""``python -m executive`` is ``surgex``."""

import sys

from executive.cli import main

sys.exit(main())
