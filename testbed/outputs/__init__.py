"""Outputs: Rerun recordings (layout, writing, reading back, overlays) and figures."""
