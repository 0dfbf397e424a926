"""Tests of testbed.realism."""
