"""The shape every ``cdpr <command>`` entry point shares: parse, run, turn a ConfigError into exit 2."""

from __future__ import annotations

import argparse
import sys
from typing import Callable

from stack.errors import ConfigError

__all__ = ["command_main"]


def command_main(prog: str, add_arguments: Callable[[argparse.ArgumentParser], None],
                 run: Callable[[argparse.Namespace], int], argv=None, description: str | None = None) -> int:
    """Parse ``argv`` with the command's arguments and run it.

    Exit status: what ``run`` returns; 2 for bad arguments (argparse's own message) or a configuration
    error (``<prog>: configuration error: <file>: <key>: <expected>`` on stderr).
    """
    p = argparse.ArgumentParser(prog=prog, description=description)
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return int(run(args) or 0)
    except ConfigError as e:
        print(f"{prog}: configuration error: {e}", file=sys.stderr)
        return 2
