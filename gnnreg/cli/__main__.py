"""``python -m gnnreg.cli``: the ``gnnreg`` console script."""

import sys

from gnnreg.cli import main

sys.exit(main())
