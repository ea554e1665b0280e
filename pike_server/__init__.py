"""PIKE: the server that coordinates AIKE agents (paper section 2.4)."""

__version__ = "0.1.0"
