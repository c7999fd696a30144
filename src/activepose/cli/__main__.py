"""``python -m activepose.cli``."""

import sys

from . import main

sys.exit(main())
