"""Symbolic controllability (Lie brackets) of driftless systems, and the lifting functions it suggests."""
