"""``python -m nldpc ...`` (and ``torchrun -m nldpc ...``): the ``nldpc`` command."""

import sys

from .cli import main

sys.exit(main())
