"""Tests of testbed.outputs."""
