"""Tests of testbed.envs."""
