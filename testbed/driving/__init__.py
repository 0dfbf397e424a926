"""Driving: scripted maneuvers and tracks, one run on a plant, and campaigns of runs on an executor."""
