"""`python -m mobody.cli ...` (how the grid runner starts each cell)."""

import sys

from mobody.cli import main

sys.exit(main())
