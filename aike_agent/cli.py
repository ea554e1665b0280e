"""The ``aike`` command: offline exploration, benchmarks, the Pioneer tools, fleet agents."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from aike_agent.errors import UsageError


class _Parser(argparse.ArgumentParser):
    """argparse that exits 2 with one line (no usage dump) on a bad argument."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The parser with every subcommand registered by its own module."""
    from aike_agent import explore_cli, run_cli
    from aike_agent.robot import pioneer_cli

    parser = _Parser(prog="aike", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    explore_cli.register(sub)
    pioneer_cli.register(sub)
    run_cli.register(sub)
    return parser


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--start -1.5,2`` would read as an option to argparse: join it as ``--start=-1.5,2``."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in ("--start",) and i + 1 < len(argv) and argv[i + 1].startswith("-"):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: parse, dispatch, and turn a usage error into one line and exit 2."""
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(list(sys.argv[1:] if argv is None else argv)))
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"aike: error: {exc}", file=sys.stderr)  # noqa: T201 - CLI output
        return 2
    except Exception as exc:  # noqa: BLE001 - a bug is one line for the user, not a traceback
        if os.environ.get("AIKE_DEBUG"):
            raise
        print(  # noqa: T201 - CLI output
            f"aike: internal error: {type(exc).__name__}: {exc} (AIKE_DEBUG=1 shows the traceback)",
            file=sys.stderr,
        )
        return 1
    except KeyboardInterrupt:
        print("aike: interrupted", file=sys.stderr)  # noqa: T201 - CLI output
        return 130


if __name__ == "__main__":
    sys.exit(main())
