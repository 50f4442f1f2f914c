"""``python -m scooterdeck``: the same as the ``scooterdeck`` command."""

import sys

from scooterdeck.cli import main

sys.exit(main())
