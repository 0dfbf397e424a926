"""Tests of testbed.koopman."""
