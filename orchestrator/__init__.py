"""Runs: the in-process engine, experiments and reports, and the orchestrator process."""
