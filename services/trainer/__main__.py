"""``python -m mfrpinp.services.trainer`` is ``mfrpinp service trainer``."""

import sys

from mfrpinp.cli import app

app(args=["service", "trainer", *sys.argv[1:]], prog_name="mfrpinp service trainer")
