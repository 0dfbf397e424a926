"""Helpers the tests share (none of them is used by the package)."""
