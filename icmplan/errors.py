"""Errors raised on bad input (SPEC §8).

Every message is one line that names the file, line, key or field at fault; the command line
prints it and exits with status 2.
"""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad input: a malformed file, an unknown key, a value out of range, a NaN command."""
