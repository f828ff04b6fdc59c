"""The pure layers stay light (no torch behind rectangles, transforms, encoding, ranking or Cornell files)
and the process settings the CLI makes do what they say."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest


def test_math_and_readers_do_not_import_torch() -> None:
    code = (
        "import sys\n"
        "import graspbag.core.grasp, graspbag.core.metric, graspbag.core.transforms, graspbag.core.beliefmaps, graspbag.core.ranking\n"
        "import graspbag.core.qualitymaps\n"
        "import graspbag.datasets.cornell, graspbag.cli.main\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "assert 'graspbag.core.native' not in sys.modules, 'the kernels loaded before they are used'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_pipeline_commands_make_openmp_threads_sleep_unless_told_otherwise() -> None:
    """Set before torch loads (OpenMP reads it once); a user's own setting wins; too late, nothing."""
    code = (
        "import os, sys\n"
        "from graspbag.cli.options import sleeping_openmp_threads\n"
        "sleeping_openmp_threads()\n"
        "print(os.environ.get('OMP_WAIT_POLICY'))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, env=env)
    assert out.stdout.strip() == "PASSIVE"
    out = subprocess.run(
        [sys.executable, "-c", code],
        check=True,
        capture_output=True,
        text=True,
        env={**env, "OMP_WAIT_POLICY": "ACTIVE"},
    )
    assert out.stdout.strip() == "ACTIVE"
    late = "import torch\n" + code
    out = subprocess.run([sys.executable, "-c", late], check=True, capture_output=True, text=True, env=env)
    assert out.stdout.strip() == "None"


FREE_AND_MEASURE = """
import ctypes, os, sys
from graspbag.cli.options import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
page = os.sysconf("SC_PAGE_SIZE")
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * page
n = 24 << 20
p = libc.malloc(n)
ctypes.memset(p, 1, n)
held = rss()
libc.free(p)
print((held - rss()) >> 20)
"""


def test_freed_memory_stays_in_the_process() -> None:
    """A freed 24 MB block goes back to the system by default (glibc maps it) and stays in the process
    once ``keep_freed_memory`` ran: measured as the resident size the free gives back."""
    import platform

    if platform.libc_ver()[0] != "glibc" or not Path("/proc/self/statm").exists():
        pytest.skip(
            f"keep_freed_memory acts on glibc only (this is {platform.libc_ver()[0] or platform.system()})"
        )
    returned = {
        mode: int(
            subprocess.run(
                [sys.executable, "-c", FREE_AND_MEASURE, mode], check=True, capture_output=True, text=True
            ).stdout
        )
        for mode in ("default", "keep")
    }
    assert returned["default"] >= 20 and returned["keep"] <= 1, returned


PURE_NUMPY = [
    "test_grasp.py", "test_metric.py", "test_transforms.py", "test_ranking.py", "test_beliefmaps.py",
    "test_gmm_kernels.py", "test_cornell_rectangles.py", "test_heatmap.py",
]  # fmt: skip


def test_the_pure_numpy_tests_pass_without_torch() -> None:
    """The geometry, metric, ranking and Cornell tests run in a process where torch cannot be imported."""
    tests = Path(__file__).parent
    code = (
        "import sys\n"
        "sys.modules['torch'] = None  # import torch now raises\n"
        "import pytest\n"
        "sys.exit(pytest.main(['-q', '-p', 'no:cacheprovider', *sys.argv[1:]]))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, *(str(tests / t) for t in PURE_NUMPY)],
        capture_output=True,
        text=True,
        cwd=tests.parent,
    )
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
    assert " passed" in done.stdout.splitlines()[-1]
