"""Tuning a controller's weights and structure on training references (``search.tune``)."""
