"""Tests of testbed.control."""
