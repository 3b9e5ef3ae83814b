"""``python -m sb3_mwm``: see :mod:`sb3_mwm.cli`."""

import sys

from sb3_mwm.cli import main

sys.exit(main())
