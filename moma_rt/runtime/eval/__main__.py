"""``python -m moma_rt.runtime.eval``: the same as ``moma-eval``."""

import sys

from .cli import main

sys.exit(main())
