"""Tests of testbed.studies."""
