"""The root of mfrpinp's bad-input errors.

Every error that means "this input (config, file, key, wire payload, log, recording) is wrong"
derives from :class:`MfrpinpError`, so a caller can catch them all in one place: the CLI maps
any of them to a one-line ``error: ...`` and exit code 2. It is a :class:`ValueError` too, so
``except ValueError`` around the older APIs keeps working.
"""

from __future__ import annotations


class MfrpinpError(ValueError):
    """Bad input that mfrpinp refuses with a message naming what is wrong."""


__all__ = ["MfrpinpError"]
