"""``python -m mfrpinp.services.calibrator`` is ``mfrpinp service calibrator``."""

import sys

from mfrpinp.cli import app

app(args=["service", "calibrator", *sys.argv[1:]], prog_name="mfrpinp service calibrator")
