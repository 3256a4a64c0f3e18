"""``python -m mfrpinp.services.inference`` is ``mfrpinp service inference``."""

import sys

from mfrpinp.cli import app

app(args=["service", "inference", *sys.argv[1:]], prog_name="mfrpinp service inference")
