"""`gendp_server.memory.keep_freed_memory`: freed large buffers are reused, not faulted in
afresh. Measured by the kernel's minor page-fault count of a child process (a count, not a
time: it does not depend on how busy the machine is)."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
    reason="glibc malloc settings",
)

CHILD = """
import json, resource
import torch
from gendp_server.memory import keep_freed_memory
kept = keep_freed_memory()
def work():
    # a per-frame pattern: a 48 MB activation and a 20 MB one, made and freed each call
    a = torch.ones(12_000_000)
    b = torch.ones(5_000_000)
    return float(a[0] + b[0])
for _ in range(3):
    work()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(30):
    work()
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 30
print(json.dumps({"kept": kept, "faults_per_call": faults}))
"""


def _child(**env: str) -> dict:
    full = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    full.pop("GENDP_KEEP_FREED_MEMORY", None)
    full.update(env)
    out = subprocess.run(
        [sys.executable, "-c", CHILD], env=full, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_kept_memory_is_reused_without_page_faults() -> None:
    kept = _child()
    default = _child(GENDP_KEEP_FREED_MEMORY="0")
    assert kept["kept"] is True and default["kept"] is False
    # glibc gives the 48 MB buffer (11,700 pages of 4 KiB) back on free and faults it in
    # again. How many faults that takes is the kernel's: on this VM's kernel 6,800-12,500 a
    # call between runs (some of it mapped in larger pieces), loaded or quiet. So the floor
    # is "thousands", and the claim is the ratio below.
    assert default["faults_per_call"] > 2_000
    # kept: none in most runs; in about one run in five the buffers move and 2 calls fault
    # one in afresh (over 10 calls: 2,344 a call on average); over 30, under a third
    assert kept["faults_per_call"] < default["faults_per_call"] / 3


def test_the_users_malloc_variables_win() -> None:
    assert _child(MALLOC_MMAP_THRESHOLD_="131072")["kept"] is False


def test_applies_once_and_reports_the_same(monkeypatch: pytest.MonkeyPatch) -> None:
    from gendp_server import memory

    monkeypatch.setattr(memory, "_applied", None)
    monkeypatch.delenv(memory.ENV, raising=False)
    monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_", raising=False)
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    first = memory.keep_freed_memory()
    monkeypatch.setenv(memory.ENV, "0")  # later changes do not undo what was applied
    assert memory.keep_freed_memory() is first is True
