"""Simulated environments that know the true value of a policy."""
