"""Command line: ``depthguided demo | filter | match | eval | verify | sfm``, one module per command group.

Every user error (missing or unreadable file, wrong shape, bad option) prints one clear line
``depthguided: error: ...`` and exits with code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional

from ..allocator import keep_freed_memory
from ..core.check import InvalidInputError
from . import demo, evaluate, filter, match, sfm, verify
from .common import CLIError

__all__ = ["main", "build_parser", "run_parsed"]

#: the command groups, in the order ``depthguided --help`` lists them
COMMANDS = (demo, filter, match, evaluate, verify, sfm)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="depthguided", description="Depth-guided local outlier rejection of feature matches.")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    # this process filters batches: freed memory is kept for reuse (glibc), see depthguided_torch.allocator
    keep_freed_memory()
    return run_parsed(build_parser().parse_args(argv))


def run_parsed(args) -> int:
    """Run a parsed sub-command: user errors print one line and return 2, Ctrl-C returns 130."""
    try:
        return args.func(args)
    except (CLIError, InvalidInputError, OSError, ImportError) as exc:
        print(f"depthguided: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("depthguided: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
