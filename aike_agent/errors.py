"""Errors the agent's commands turn into one clear line and exit status 2."""

from __future__ import annotations


class UsageError(Exception):
    """Bad arguments or unreadable input: shown to the user as one line, exit status 2."""
