"""Error types that map to exit codes.

Every error a user can cause by what they pass in is an ``LscInputError`` (exit 2, one
line). ``LscInternalError`` (exit 1) is a bug in lsc. The CLI turns both into a one-line
message unless ``--debug`` is set.
"""

from __future__ import annotations


class LscError(Exception):
    """Base class; ``exit_code`` is what the CLI returns."""

    exit_code = 1


class LscInputError(LscError):
    """Bad usage or bad input: the message names the problem in one line."""

    exit_code = 2


class LscInternalError(LscError):
    """Something inside lsc went wrong; not the user's fault."""

    exit_code = 1
