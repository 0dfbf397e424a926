"""Tests of testbed.driving."""
