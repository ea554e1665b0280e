"""PIKE: the server that coordinates AIKE agents (paper section 2.4)."""

from __future__ import annotations

import contextlib
import warnings

__version__ = "0.1.0"

# FastAPI's telemetry imports ``opentelemetry._logs``, which warns on import since
# opentelemetry 1.46. Import it once here under a narrow filter so that the warning (not ours,
# harmless) does not fail test runs that treat warnings as errors.
with warnings.catch_warnings(), contextlib.suppress(ImportError):
    warnings.filterwarnings(
        "ignore", message=r"The opentelemetry\._logs module is deprecated",
        category=DeprecationWarning,
    )
    import opentelemetry._logs  # noqa: F401
