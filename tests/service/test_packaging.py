"""The Docker image's install steps, checked without a Docker engine: the Dockerfile
installs protocols, client and server and runs `gendp-server serve` with a health check,
and those three folders build into wheels that carry the service and its entry point."""

from __future__ import annotations

import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"


def _instructions() -> list[tuple[str, str]]:
    text = DOCKERFILE.read_text().replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            op, _, rest = line.partition(" ")
            out.append((op.upper(), rest.strip()))
    return out


def test_dockerfile_installs_the_three_distributions_and_serves() -> None:
    ins = _instructions()
    ops = [op for op, _ in ins]
    assert ops[ops.index("FROM") - 1] == "ARG"  # the CUDA base is a build argument
    base = dict(a.split("=", 1) for op, a in ins if op == "ARG" and "=" in a)
    assert base["CUDA_IMAGE"].startswith("nvidia/cuda:") and "runtime" in base["CUDA_IMAGE"]
    assert "download.pytorch.org/whl/cu" in base["TORCH_INDEX_URL"]
    copies = [a for op, a in ins if op == "COPY"]
    assert copies == ["protocols /src/protocols", "client /src/client", "server /src/server"]
    runs = " ".join(a for op, a in ins if op == "RUN")
    assert re.search(r"pip install /src/protocols /src/client /src/server", runs)
    assert '--index-url "$TORCH_INDEX_URL"' in runs
    entry = [a for op, a in ins if op == "ENTRYPOINT"]
    assert entry == ['["gendp-server", "serve"]']
    health = [a for op, a in ins if op == "HEALTHCHECK"]
    assert len(health) == 1 and '"gendp-server", "health"' in health[0]
    ignore = [
        ln.strip()
        for ln in (ROOT / ".dockerignore").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    ]
    assert ignore[0] == "*" and {"!protocols/", "!client/", "!server/"} <= set(ignore)


@pytest.mark.timeout(300)
def test_the_three_folders_build_into_wheels_with_the_server_entry_point(tmp_path) -> None:
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
           "-w", str(tmp_path), str(ROOT / "protocols"), str(ROOT / "client"), str(ROOT / "server")]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=280)
    assert done.returncode == 0, done.stderr[-2000:]
    wheels = {p.name.split("-")[0]: p for p in tmp_path.glob("*.whl")}
    assert set(wheels) == {"gendp_protocols", "gendp_client", "gendp_server"}
    with zipfile.ZipFile(wheels["gendp_server"]) as z:
        names = set(z.namelist())
        for mod in ("server", "worker", "sessions", "config", "checkpoint_pipeline", "metrics"):
            assert f"gendp_server/service/{mod}.py" in names, mod
        ep = next(n for n in names if n.endswith("entry_points.txt"))
        assert "gendp-server = gendp_server.cli:main" in z.read(ep).decode()


def test_console_script_is_installed_and_answers() -> None:
    exe = Path(sys.executable).parent / "gendp-server"
    assert exe.exists()
    out = subprocess.run([str(exe), "serve", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "--checkpoint" in out.stdout
    bad = subprocess.run(
        [str(exe), "health", "--config", "/nonexistent.yaml"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2 and "does not exist" in bad.stderr
