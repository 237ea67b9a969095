"""Functional core: deterministic, I/O-free estimators, adapters and feedforward."""
