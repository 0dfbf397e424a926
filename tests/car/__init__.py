"""Tests of testbed.car."""
