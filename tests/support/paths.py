"""Where the tests find the repository's files, wherever a test module sits under tests/."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
"""The repository's root (the folder of pyproject.toml)."""
GOLDENS = REPO / "tests" / "goldens"
"""Golden files: what the code must keep writing, byte for byte."""
