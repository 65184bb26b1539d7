"""The rehearsal package is the floor above both bridges: it needs no torch and no
server, and nothing in the other packages imports it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

CODE = """
import importlib, pkgutil, sys
import gendp_rehearsal
for m in pkgutil.walk_packages(gendp_rehearsal.__path__, "gendp_rehearsal."):
    importlib.import_module(m.name)
print(",".join(m for m in ("torch", "gendp_server") if m in sys.modules))
"""


def test_rehearsal_imports_without_torch_or_server() -> None:
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


def test_no_other_package_imports_the_rehearsal() -> None:
    offenders = [
        str(p.relative_to(ROOT))
        for folder in ("protocols", "client", "server", "sim_bridge", "robot_bridge", "viewer")
        for p in (ROOT / folder).rglob("*.py")
        if "gendp_rehearsal" in p.read_text(errors="ignore")
    ]
    assert offenders == []
