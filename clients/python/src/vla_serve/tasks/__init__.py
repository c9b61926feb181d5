"""Simulated tasks for closed-loop evaluation (``python -m vla_serve.eval``)."""
