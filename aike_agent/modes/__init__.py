"""The agent's modes, one module each: explore, navigate, refine (``aike_agent.agent`` runs
them)."""
