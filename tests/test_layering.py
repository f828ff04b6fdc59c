"""The pure layers stay light: no torch behind rectangles, transforms, encoding or Cornell files."""

from __future__ import annotations

import subprocess
import sys


def test_math_and_readers_do_not_import_torch() -> None:
    code = (
        "import sys\n"
        "import graspbag.grasp, graspbag.metric, graspbag.transforms, graspbag.beliefmaps, graspbag.ranking\n"
        "import graspbag.datasets.cornell, graspbag.cli.main\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "assert 'numba' not in sys.modules, 'numba was imported (the EM kernel compiles when first used)'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
