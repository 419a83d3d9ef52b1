"""``python -m controlbench.cli``: the same as the ``controlbench`` command."""

import sys

from controlbench.cli import main

sys.exit(main())
