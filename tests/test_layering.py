"""The pure layers stay light: no torch behind rectangles, transforms, encoding or Cornell files."""

from __future__ import annotations

import os
import subprocess
import sys


def test_math_and_readers_do_not_import_torch() -> None:
    code = (
        "import sys\n"
        "import graspbag.core.grasp, graspbag.core.metric, graspbag.core.transforms, graspbag.core.beliefmaps, graspbag.core.ranking\n"
        "import graspbag.datasets.cornell, graspbag.cli.main\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "assert 'numba' not in sys.modules, 'numba was imported (the EM kernel compiles when first used)'\n"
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


def test_freed_memory_is_kept_on_glibc() -> None:
    import platform

    from graspbag.cli.options import keep_freed_memory

    applied = keep_freed_memory()
    assert applied == (platform.system() == "Linux" and platform.libc_ver()[0] == "glibc")
