"""``python -m torchsph ...`` (also under torchrun / mpirun)."""

import sys

from .cli import main

sys.exit(main())
