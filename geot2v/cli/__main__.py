"""``python -m geot2v.cli``: the same as the ``geot2v`` command."""

import sys

from geot2v.cli import main

sys.exit(main())
