"""Tests of testbed.plants."""
