"""The robot-side packages must import without pulling in torch."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest

MODULES = [
    "gendp_protocols",
    "gendp_protocols.codec",
    "gendp_protocols.episodes",
    "gendp_protocols.synthetic",
    "gendp_protocols.rotations",
    "gendp_protocols.keys",
]


def loaded_heavy_modules(module: str) -> list[str]:
    code = (
        f"import sys, importlib; importlib.import_module({module!r}); "
        "print(','.join(m for m in ('torch', 'transformers', 'sapien', 'zenoh') "
        "if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    return [m for m in out.stdout.strip().split(",") if m]


@pytest.mark.parametrize("module", MODULES)
def test_protocols_import_without_torch(module: str) -> None:
    assert loaded_heavy_modules(module) == []


def test_client_imports_without_torch() -> None:
    if importlib.util.find_spec("gendp_client") is None:
        pytest.skip("gendp_client is not installed")
    try:
        heavy = loaded_heavy_modules("gendp_client")
    except subprocess.CalledProcessError as e:
        pytest.fail(f"import gendp_client failed: {e.stderr[-2000:]}")
    assert "torch" not in heavy
