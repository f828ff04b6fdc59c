"""Every graspbag command reads every graspbag output, and the viewer decodes all of it: over every
shipped fixture and every input kind (MCAP protobuf and JSON, ROS 1 bags written by rosbags, ROS 2 bags
with sqlite3 and MCAP storage, an old ROS 2 bag without message definitions, two schemas on one topic)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import pytest
from click.testing import CliRunner
from graspbag.cli.main import cli

from tests import hostile
from tests.helpers import FIXTURES, viewer

INPUTS: dict[str, Callable[[Path], Path]] = {
    "foxglove_protobuf": lambda tmp: FIXTURES / "foxglove_protobuf.mcap",
    "foxglove_json": lambda tmp: FIXTURES / "foxglove_json.mcap",
    "ros1_bag": lambda tmp: FIXTURES / "ros1.bag",
    "ros2_mcap": lambda tmp: FIXTURES / "ros2_mcap",
    "ros2_sqlite3": lambda tmp: FIXTURES / "ros2_sqlite3",
    "ros2_without_definitions": lambda tmp: hostile.ros2_bag_without_definitions(tmp / "old", 4),
    "two_schemas_on_one_topic": lambda tmp: hostile.two_schemas_on_one_topic_mcap(tmp / "two.mcap", 4),
}


@pytest.fixture(scope="module", params=sorted(INPUTS))
def output(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp(request.param)
    out = tmp / "out.mcap"
    result = CliRunner().invoke(cli, ["run", str(INPUTS[request.param](tmp)), "-o", str(out), "--copy-input"])
    assert result.exit_code == 0, result.output
    return out


def _schemas(path: Path) -> list[tuple[str, str, str, bytes]]:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [
        (
            c.topic,
            summary.schemas[c.schema_id].name,
            summary.schemas[c.schema_id].encoding,
            summary.schemas[c.schema_id].data,
        )
        for c in summary.channels.values()
    ]


def test_the_viewer_decodes_every_message_of_every_output(output: Path) -> None:
    [report] = viewer(output)
    assert report["undecodable"] == 0 and report["refused"] == {} and report["unpaired"] == 0, report
    assert report["annotations"] > 0


def test_no_schema_is_empty_and_ros1_names_are_ros1(output: Path) -> None:
    for topic, name, encoding, data in _schemas(output):
        assert data.strip(), f"{topic}: empty {encoding} schema {name}"
        if encoding == "ros1msg":
            assert "/msg/" not in name, f"{topic}: a ROS 2 name in a ros1msg schema: {name}"


def test_one_schema_per_output_topic(output: Path) -> None:
    by_topic: dict[str, set[tuple[str, str]]] = {}
    for topic, name, encoding, _ in _schemas(output):
        by_topic.setdefault(topic, set()).add((name, encoding))
    assert all(len(v) == 1 for v in by_topic.values()), by_topic


def test_every_command_reads_the_output(output: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    info = runner.invoke(cli, ["info", str(output)])
    assert info.exit_code == 0 and "/graspbag/latency" in info.output, info.output

    sheet = tmp_path / "sheet.png"
    preview = runner.invoke(cli, ["preview", str(output), "-o", str(sheet)])
    assert preview.exit_code == 0, preview.output
    assert cv2.imread(str(sheet)) is not None

    layout = tmp_path / "layout.json"
    assert runner.invoke(cli, ["layout", str(output), "-o", str(layout)]).exit_code == 0
    doc = json.loads(layout.read_text())
    topics = {t for t, *_ in _schemas(output)}
    shown = {v["imageMode"]["imageTopic"] for k, v in doc["configById"].items() if k.startswith("Image!")}
    assert shown and shown <= topics

    base = tmp_path / "baseline.json"
    assert runner.invoke(cli, ["baseline", str(output), "-o", str(base)]).exit_code == 0
    same = runner.invoke(cli, ["compare", str(base), str(output), "--min-agreement", "1"])
    assert same.exit_code == 0, same.output
    itself = runner.invoke(cli, ["compare", str(output), str(output), "--min-agreement", "1"])
    assert itself.exit_code == 0, itself.output

    # The output is a recording too: its copied camera topics run again (graspbag's heatmaps do not).
    again = tmp_path / "again.mcap"
    rerun = runner.invoke(
        cli, ["run", str(output), "-o", str(again), "--summary-json", str(tmp_path / "s.json")]
    )
    assert rerun.exit_code == 0, rerun.output
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["frames_failed"] == 0 and summary["frames_ok"] > 0
    assert not any("/heatmap" in t for t in summary["per_topic"]), summary["per_topic"]


def test_two_schemas_on_a_topic_are_two_sources(tmp_path: Path) -> None:
    """The first schema keeps the topic, the second is processed as /cam~2 with outputs of its own,
    and the mapping is in the graspbag.run metadata."""
    src = hostile.two_schemas_on_one_topic_mcap(tmp_path / "two.mcap", 3)
    out = tmp_path / "out.mcap"
    result = CliRunner().invoke(cli, ["run", str(src), "-o", str(out), "--copy-input"])
    assert result.exit_code == 0, result.output
    schemas = {(t, n) for t, n, *_ in _schemas(out)}
    assert {("/cam", "sensor_msgs/msg/Image"), ("/cam~2", "foxglove.RawImage")} <= schemas
    assert {
        ("/graspbag/cam/annotations", "foxglove.ImageAnnotations"),
        ("/graspbag/cam~2/annotations", "foxglove.ImageAnnotations"),
    } <= schemas
    from graspbag.io.outputs import run_metadata

    run = run_metadata(out)["graspbag.run"]
    assert json.loads(run["sources"]) == {
        "/cam~2": {
            "topic": "/cam",
            "schema": "foxglove.RawImage",
            "schema_encoding": "protobuf",
            "message_encoding": "protobuf",
        }
    }
    assert run_metadata(out)["graspbag.overlays"] == {
        "/graspbag/cam/annotations": "/cam",
        "/graspbag/cam~2/annotations": "/cam~2",
    }


def test_a_bag_without_definitions_gets_the_type_stores_definition(tmp_path: Path) -> None:
    from rosbags.typesys import Stores, get_typestore

    src = hostile.ros2_bag_without_definitions(tmp_path / "old", 2)
    out = tmp_path / "out.mcap"
    assert CliRunner().invoke(cli, ["run", str(src), "-o", str(out), "--copy-input"]).exit_code == 0
    [(name, data)] = [(n, d) for t, n, e, d in _schemas(out) if t == "/camera/image"]
    text, _ = get_typestore(Stores.ROS2_HUMBLE).generate_msgdef("sensor_msgs/msg/Image", ros_version=2)
    assert name == "sensor_msgs/msg/Image" and data.decode() == text
    assert "MSG: builtin_interfaces/Time" in text  # the dependencies, as rosbag2's MCAP storage writes them
