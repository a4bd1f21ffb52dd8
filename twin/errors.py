"""The one error base of hqm-twin.

Every error a user can cause (a bad flag, file, scenario, config, key expression, payload)
derives from :class:`HqmError`, with a message that names the input and, where there is
one, the fix. The ``hqm`` command is the one place that turns it into a single line on
stderr and an exit status: :attr:`HqmError.exit_status` (2 for a usage mistake, 1 for a
failure). Library code raises; it never prints and never calls ``sys.exit``.
"""

from __future__ import annotations


class HqmError(Exception):
    """A failure the user can act on. ``str(e)`` is one line, for the user."""

    exit_status = 1


class UsageError(HqmError, ValueError):
    """The command line asks for something that cannot be done as written (a bad value:
    also a ``ValueError``)."""

    exit_status = 2
