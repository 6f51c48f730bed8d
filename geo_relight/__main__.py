"""``python -m geo_relight`` is the ``geo-relight`` command."""

import sys

from .cli import main

sys.exit(main())
