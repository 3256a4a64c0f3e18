"""How a process that held a Zenoh session ends: the service commands and the router.

No zenoh import here: the CLI imports this module at its start."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from typing import NoReturn


def exit_process(code: int) -> NoReturn:
    """End a process that holds (or held) a Zenoh session with ``code`` now, skipping the
    interpreter's teardown.

    The caller has stopped: its bus is closed (or given up on,
    :func:`mfrpinp.bus.session.close_within`), its recordings and checkpoints are written.
    What teardown would still do is drop Zenoh's native objects while their threads may wait
    for the GIL, a known way for such a process to hang at exit (zenoh-python #434) and so to
    outlive its launcher's grace period.
    """
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)
