"""gnnreg.runtime: the gnnreg commands' malloc settings keep freed memory for reuse."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from gnnreg.runtime import glibc

ROOT = Path(__file__).resolve().parents[1]

# a convolution, a sum and an activation over 32 MiB maps, five passes; prints whether the settings
# were applied and the fewest page faults of a pass after the first (a freed block is reused once
# one of the right size and alignment is free: torch asks for 64-byte alignment, so the very first
# re-allocation may still grow the heap)
PROBE = """
import resource, torch
from gnnreg.runtime import retain_freed_memory
print(retain_freed_memory())
torch.manual_seed(0)
conv = torch.nn.Conv3d(8, 8, 3, padding=1)
x = torch.rand(1, 8, 128, 128, 64)
faults = []
for _ in range(5):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    with torch.inference_mode():
        float(torch.relu(conv(x) + x).sum())
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(min(faults[1:]))
"""
PAGES = 8 * 128 * 128 * 64 * 4 // 4096  # one map's 4 KiB pages


def _probe(env_value: str | None) -> tuple[bool, int]:
    import os

    env = {k: v for k, v in os.environ.items() if k != "GNNREG_MALLOC"}
    if env_value is not None:
        env["GNNREG_MALLOC"] = env_value
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    return out[0] == "True", int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux") or glibc() is None, reason="glibc's mallopt only")
def test_freed_memory_is_reused_without_page_faults():
    applied, faults = _probe(None)
    assert applied and faults < PAGES // 8, faults  # a later pass reuses the earlier passes' pages
    applied, faults = _probe("system")  # the C library's own settings: every page faulted in again
    assert not applied
    thp = Path("/sys/kernel/mm/transparent_hugepage/enabled")
    if not (thp.is_file() and "[always]" in thp.read_text()):  # 2 MiB pages would fault 512x less
        assert faults > PAGES, faults
