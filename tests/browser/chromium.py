"""Debian's Chromium under Playwright, quiet and off the network (the browser tests and the
dashboard's screenshot and frame benchmark both start it this way)."""

from __future__ import annotations

import os
from typing import Any

CHROMIUM = os.environ.get("PIKE_TEST_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]


def chromium_missing() -> str | None:
    """Why Chromium cannot be started here, or None when it can."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install playwright)"
    if not os.access(CHROMIUM, os.X_OK):
        return f"no Chromium at {CHROMIUM} (apt-get install -y chromium)"
    return None


def launch_chromium(playwright: Any) -> Any:
    """Chromium (Playwright cannot fetch its own browser here: it uses the system one)."""
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
