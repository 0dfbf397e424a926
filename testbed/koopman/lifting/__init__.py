"""Lifting dictionaries Psi: the base class, the concrete dictionaries, the wrappers (no raw heading, the lateral
motion) and their registry of names."""
