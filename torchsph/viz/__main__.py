"""``python -m torchsph.viz plot|animate|report RUN``."""

import sys

from .command import main

sys.exit(main())
