"""How a command reports an error its user can fix: one line on stderr, no traceback.

``pointact -v COMMAND ...`` re-raises instead, so the traceback is one flag away.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["report_error"]


def report_error(command: str, err: Exception, args: argparse.Namespace, *, code: int = 1,
                 hint: bool = False) -> int:
    """Print ``pointact COMMAND: <err>`` on stderr and return ``code`` (re-raise ``err`` under ``-v``).

    ``hint`` adds a second line naming the ``-v`` flag. Call it from the ``except`` block that caught ``err``.
    """
    if getattr(args, "verbose", False):
        raise err
    tail = f"\n(run `pointact -v {command.split()[0]} ...` for the traceback)" if hint else ""
    print(f"pointact {command}: {err}{tail}", file=sys.stderr)  # noqa: T201 - CLI error line
    return code
