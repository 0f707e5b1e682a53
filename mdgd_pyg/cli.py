"""The ``mdgd`` command line: one sub-command per module in ``mdgd_pyg.commands``.

Each command module defines ``add_parser(subparsers)`` and ``run(args) -> int``. Errors a user can cause
(:class:`mdgd_pyg.errors.MdgdError`) are printed as one line and exit non-zero, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from mdgd_pyg.errors import MdgdError

COMMANDS = ("register", "demo", "sync", "train")  # module names under mdgd_pyg.commands, in help order


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mdgd", description="Learned multiview point cloud registration (MDGD).")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"mdgd_pyg.commands.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except MdgdError as err:
        print(f"mdgd {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
