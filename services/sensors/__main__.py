"""``python -m mfrpinp.services.sensors`` is ``mfrpinp service sensors``."""

import sys

from mfrpinp.cli import app

app(args=["service", "sensors", *sys.argv[1:]], prog_name="mfrpinp service sensors")
