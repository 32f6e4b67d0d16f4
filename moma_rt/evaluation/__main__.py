"""``python -m moma_rt.evaluation``: the same as ``moma-eval``."""

import sys

from .cli import main

sys.exit(main())
