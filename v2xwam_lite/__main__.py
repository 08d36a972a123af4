"""``python -m v2xwam_lite``: the command line of :mod:`v2xwam_lite.cli`."""
import sys

from .cli import main

sys.exit(main())
