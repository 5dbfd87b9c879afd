"""Frozen copies of the numpy implementations that the per-step paths replaced: the equality
tests hold the new paths to them (to 1e-12). Not used by the project."""
