"""The README's Python example is examples/bag_plan.py, and it runs: a map from a ROS 2 bag
and a plan through it, against a real server."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from conftest import REPO

EXAMPLE = REPO / "client" / "python" / "examples" / "bag_plan.py"


def readme_snippet() -> str:
    text = (REPO / "README.md").read_text()
    section = text.split("\n## Python\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.DOTALL)
    assert len(blocks) == 1, "the README's Python section has one python block"
    return blocks[0]


def test_the_readme_example_is_the_example_script():
    assert readme_snippet() == EXAMPLE.read_text()


def test_the_example_builds_a_map_from_a_bag_and_plans_through_it(start_server):
    server = start_server()
    env = dict(os.environ, CANOPY_ADDRESS=server.addr)
    run = subprocess.run(
        [sys.executable, str(EXAMPLE)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    count, status, boxes = re.fullmatch(
        r"(\d+) clouds, (\w+) \((\d+), 3\) (\d+) boxes\n", run.stdout
    ).group(1, 2, 4)
    assert (int(count), status) == (3, "SUCCESS") and int(boxes) > 0, run.stdout
    info = server.client().info()
    assert info.frames_ingested == 3
