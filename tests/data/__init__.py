"""Tests of testbed.data."""
