"""``python -m vidman.cli``: the ``vidman`` command."""

import sys

from vidman.cli import main

sys.exit(main())
