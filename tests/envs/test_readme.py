"""The README's Gymnasium example runs exactly as written: its code block is taken from README.md and run in a
fresh interpreter, with Gymnasium's warnings (``check_env``'s findings among them) as errors, and leaves the frame
it promises."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"
SECTION = "## Reinforcement learning: the Gymnasium environment"


def readme_example() -> str:
    """The first ``python`` code block of the README's Gymnasium section."""
    text = README.read_text(encoding="utf-8")
    assert text.count(SECTION) == 1, f"README.md has no single section {SECTION!r}"
    section = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"^```python\n(.*?)^```$", section, flags=re.DOTALL | re.MULTILINE)
    assert blocks, f"no python code block in README.md's {SECTION!r}"
    return blocks[0]


def test_readme_example_is_a_random_policy_and_check_env() -> None:
    code = readme_example()
    assert 'render_mode="rgb_array"' in code and "check_env(" in code and "action_space.sample()" in code
    assert len(code.strip().splitlines()) <= 16  # short, as the README promises a newcomer


_RUN = """
import json, sys
names = {"__name__": "__main__"}
exec(compile(sys.stdin.read(), "README.md", "exec"), names)
frame = names["frame"]
colours = len({*map(tuple, frame.reshape(-1, 3))})
print(json.dumps({"shape": frame.shape, "dtype": str(frame.dtype), "colours": colours}))
"""


def test_readme_example_runs_as_written() -> None:
    environment = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}  # a newcomer's shell: the default
    done = subprocess.run(
        [sys.executable, "-W", "error::UserWarning", "-c", _RUN],
        input=readme_example(),
        capture_output=True,
        text=True,
        env=environment,
        cwd=README.parent,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "WARN" not in done.stderr, done.stderr[-3000:]
    frame = json.loads(done.stdout.strip().splitlines()[-1])
    assert frame["shape"] == [240, 320, 3] and frame["dtype"] == "uint8" and frame["colours"] >= 4
