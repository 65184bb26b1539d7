"""The robot PC never needs torch or the server: importing every gendp_robot module loads neither."""

from __future__ import annotations

import subprocess
import sys

CODE = """
import importlib, pkgutil, sys
import gendp_robot
for m in pkgutil.walk_packages(gendp_robot.__path__, "gendp_robot."):
    if m.name != "gendp_robot.cameras.realsense":
        importlib.import_module(m.name)
importlib.import_module("gendp_robot.cameras.realsense")
bad = [m for m in ("torch", "gendp_server") if m in sys.modules]
print(",".join(bad))
"""


def test_gendp_robot_imports_without_torch_or_server() -> None:
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
