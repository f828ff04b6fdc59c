"""One fuzzing process (started by ``python -m fuzz``): atheris with graspbag's modules instrumented for
coverage, libFuzzer's own options after the target's name. An exception that is not graspbag's own is a
crash; libFuzzer's ``-timeout`` and ``-rss_limit_mb`` catch hangs and runaway memory."""

from __future__ import annotations

import importlib
import sys

import atheris

#: the libraries graspbag hands untrusted bytes to, instrumented too, so that the fuzzer is guided by
#: their branches as well as graspbag's (a bag record's fields, an MCAP record's opcode)
LIBRARIES = ("mcap", "mcap_ros1", "mcap_ros2", "mcap_protobuf", "rosbags")

with atheris.instrument_imports(include=["graspbag", *LIBRARIES]):
    from fuzz import targets

    for _module in (
        "mcap.reader", "mcap.stream_reader", "mcap.data_stream", "mcap_ros1.decoder", "mcap_ros2.decoder",
        "mcap_protobuf.decoder", "rosbags.highlevel", "rosbags.rosbag1", "rosbags.rosbag2",
        "rosbags.serde", "rosbags.typesys",
        "graspbag.io.recordings", "graspbag.io.mcapreader", "graspbag.io.bagreader", "graspbag.io.mcapscan",
        "graspbag.io.mcaprecords", "graspbag.io.mcapsummary",
        "graspbag.io.ros1walk", "graspbag.io.images",
        "graspbag.datasets.cornell", "graspbag.model.checkpoint", "graspbag.review.compare.sides",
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
