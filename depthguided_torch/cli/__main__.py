"""``python -m depthguided_torch.cli``: the same as ``depthguided``."""

import sys

from .dispatch import main

sys.exit(main())
