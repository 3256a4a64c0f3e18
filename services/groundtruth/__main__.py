"""``python -m mfrpinp.services.groundtruth`` is ``mfrpinp service groundtruth``."""

import sys

from mfrpinp.cli import app

app(args=["service", "groundtruth", *sys.argv[1:]], prog_name="mfrpinp service groundtruth")
