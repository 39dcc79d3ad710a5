"""``python -m scara_drake``: the ``scara-drake`` command line."""

import sys

from scara_drake.app.cli import main

sys.exit(main())
