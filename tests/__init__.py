"""The test suite: a folder per stage of the package (tests/car/ tests testbed/car/), the foundation modules' tests
here, shared fixtures in conftest.py, helpers in support/ and golden files in goldens/."""
