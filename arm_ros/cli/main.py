"""`arm`: the user's command line. One module per command group registers its subcommands.

Every error a user can cause (a bad path, a missing topic, a malformed preset) ends in one line
on stderr and exit status 2, never a traceback.
"""
from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from arm_ros.cli import annotate, bags, calibrate, export, label, monitor, queue, sim, train
from arm_ros.core.errors import ArmError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="arm", description="ARM reward modelling for bimanual ALOHA robots.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log every warning as it happens")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in (sim, bags, train, annotate, export, calibrate, queue, label, monitor):
        group.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.verbose else logging.ERROR, format="%(levelname)s %(message)s")
    logging.getLogger("arm_ros.bag.notice").setLevel(logging.WARNING)  # a cut episode is news without -v too
    try:
        return args.handler(args)
    except ArmError as exc:
        print(f"arm: error: {' '.join(str(exc).split())}", file=sys.stderr)  # one line, the path named once
        return 2
    except KeyboardInterrupt:
        print("arm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
