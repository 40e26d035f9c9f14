"""Exceptions that carry a message meant for the user (a bad file or argument).

The CLI prints these without a traceback and exits with code 2; library callers can catch them
as ``ValueError``.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input from the user: the message names the file or argument and what is wrong."""
