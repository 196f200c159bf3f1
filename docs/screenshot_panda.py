"""Makes docs/img/panda_solved.png, the README's picture: a solved Panda and its targets in the
meshcat viewer, drawn by headless Chromium (``python docs/screenshot_panda.py``)."""

from pathlib import Path

import batchik
from batchik import viz

robot = batchik.load_robot("panda")
targets = robot.fk(robot.sample(60, generator=7))
res = batchik.solve(robot, targets, generator=0)
print(f"{100 * res.success_rate:.1f}% solved")
with viz.view(robot, res.q[:1], targets=targets, success=res.success) as viewer:
    out = viewer.screenshot(Path(__file__).parent / "img" / "panda_solved.png", width=640, height=420)
print(f"wrote {out}")
