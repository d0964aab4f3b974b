"""``python -m acv_core.cli``: the ``acv-stereo`` command."""

import sys

from acv_core.cli import main

sys.exit(main())
