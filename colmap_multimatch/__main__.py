"""``python -m colmap_multimatch``: the ``colmap-multimatch`` command."""

import sys

from .cli import main

sys.exit(main())
