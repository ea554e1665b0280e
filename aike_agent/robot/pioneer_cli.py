"""``aike pioneer-sim`` and ``aike pioneer probe`` (the Pioneer serial tools)."""

from __future__ import annotations

import argparse
from typing import Any


def register(sub: Any) -> None:  # argparse's _SubParsersAction is private
    """Add the Pioneer subcommands to the ``aike`` parser."""
    del sub  # filled in by the serial-driver work (issue 4)


__all__ = ["register", "argparse"]
