"""Tests of testbed.identify."""
