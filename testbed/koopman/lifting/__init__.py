"""Lifting dictionaries Psi: the base class, the concrete dictionaries and their registry."""
