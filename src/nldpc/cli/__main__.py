"""``python -m nldpc.cli ...``: the ``nldpc`` command without the console script."""

import sys

from . import main

sys.exit(main())
