"""One fuzzing process (started by ``python -m fuzz``): atheris with graspbag's modules instrumented for
coverage, libFuzzer's own options after the target's name. An exception that is not graspbag's own is a
crash; libFuzzer's ``-timeout`` and ``-rss_limit_mb`` catch hangs and runaway memory."""

from __future__ import annotations

import importlib
import sys

import atheris

with atheris.instrument_imports(include=["graspbag"]):
    from fuzz import targets

    for _module in (
        "graspbag.io.recordings", "graspbag.io.mcapscan", "graspbag.io.ros1walk", "graspbag.io.images",
        "graspbag.datasets.cornell", "graspbag.model.checkpoint", "graspbag.review.compare",
        "graspbag.review.layout",
    ):  # fmt: skip
        importlib.import_module(_module)  # imported (so instrumented) before the targets import them


def main() -> None:
    target = targets.TARGETS[sys.argv[1]]

    def one(data: bytes) -> None:
        targets.replay(target.name, data)

    atheris.Setup([sys.argv[0], *sys.argv[2:]], one)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
