"""``python -m tdcr``: the ``tdcr`` command."""

import sys

from tdcr.cli import main

sys.exit(main())
