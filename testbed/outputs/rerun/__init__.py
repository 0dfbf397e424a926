"""Rerun recordings: what a run recording holds, writing and reading it back, overlays, the viewer's views."""
