"""gendp_client must stay installable and importable on a robot PC without torch."""

from __future__ import annotations

import subprocess
import sys


def test_importing_gendp_client_leaves_torch_out() -> None:
    code = (
        "import sys, gendp_client, gendp_client.session, gendp_client.policy_client, "
        "gendp_client.scheduling; "
        "bad = sorted(m for m in ('torch', 'torchvision', 'transformers') if m in sys.modules); "
        "print(','.join(bad)); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, f"importing gendp_client imported {r.stdout.strip()} {r.stderr}"
