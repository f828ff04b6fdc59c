"""What a Foxglove user sees: every schema in the viewer's JSON Schema subset, every channel of every
output decoded as the viewer decodes it, the shipped layout, and the contact sheet."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import jsonschema
import numpy as np
import pytest
from click.testing import CliRunner
from graspbag.cli.main import cli

from graspbag.review.layout import layout_of_output
from tests.helpers import ROOT, viewer, viewer_process

SCHEMAS = sorted((ROOT / "schemas").glob("*.json"))
FIXTURE = ROOT / "fixtures" / "foxglove_protobuf.mcap"
SHIPPED_LAYOUT = ROOT / "graspbag" / "review" / "foxglove_layout.json"


def test_every_schema_is_in_the_viewers_subset() -> None:
    [report] = viewer("--schemas", *SCHEMAS)
    assert report == {"schemas": len(SCHEMAS), "failures": []}


def test_the_viewer_subset_check_can_fail(tmp_path: Path) -> None:
    """The restated parseJsonSchema refuses what the viewer refuses ($ref, type arrays)."""
    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps(
            {"type": "object", "properties": {"a": {"type": ["string", "null"]}, "b": {"$ref": "#/x"}}}
        )
    )
    done = viewer_process("--schemas", bad, timeout=60)
    assert done.returncode == 1 and 'Unsupported type [\\"string\\",\\"null\\"] for a' in done.stdout


@pytest.mark.parametrize("path", SCHEMAS, ids=lambda p: p.name)
def test_schemas_stay_valid_json_schema(path: Path) -> None:
    schema = json.loads(path.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    assert "$ref" not in path.read_text() and "null" not in json.dumps(
        [p.get("type") for p in schema["properties"].values()]
    )


def test_evaluation_results_carry_the_hypotheses_schema() -> None:
    hyp = json.loads((ROOT / "schemas" / "hypotheses.json").read_text())
    ev = json.loads((ROOT / "schemas" / "eval_result.json").read_text())
    assert ev["properties"]["hypotheses"] == hyp["properties"]["hypotheses"]


def _messages(path: Path, schema: str) -> list[dict[str, Any]]:
    from graspbag.io.outputs import records

    return [r for _, _, r in records(path, schema)]


def test_every_output_decodes_in_the_viewer(tmp_path: Path, tiny_model: Path, cornell_sample: Path) -> None:
    run_out, convert_out, eval_out = tmp_path / "run.mcap", tmp_path / "cornell.mcap", tmp_path / "eval.mcap"
    runner = CliRunner()
    assert (
        runner.invoke(cli, ["run", str(FIXTURE), "-o", str(run_out), "--model", str(tiny_model)]).exit_code
        == 0
    )
    assert (
        runner.invoke(cli, ["convert", "cornell", str(cornell_sample), "-o", str(convert_out)]).exit_code == 0
    )
    result = runner.invoke(
        cli, ["evaluate", str(convert_out), "--model", str(tiny_model), "--whole", "--mcap", str(eval_out)]
    )
    assert result.exit_code == 0, result.output
    reports = viewer(run_out, convert_out, eval_out)
    for report in reports:
        assert report["undecodable"] == 0 and report["refused"] == {} and report["unpaired"] == 0, report
        assert report["annotations"] > 0
    # The JSON payloads validate against their schemas, as other tools would check them.
    for path, title, name in (
        (run_out, "graspbag.Hypotheses", "hypotheses"),
        (convert_out, "graspbag.CornellLabel", "cornell_label"),
        (eval_out, "graspbag.EvalResult", "eval_result"),
    ):
        schema = json.loads((ROOT / "schemas" / f"{name}.json").read_text())
        messages = _messages(path, title)
        assert messages
        for m in messages:
            jsonschema.validate(m, schema)


def test_hypotheses_leave_out_what_does_not_exist(tmp_path: Path, tiny_model: Path) -> None:
    out = tmp_path / "run.mcap"
    assert (
        CliRunner().invoke(cli, ["run", str(FIXTURE), "-o", str(out), "--model", str(tiny_model)]).exit_code
        == 0
    )
    records = _messages(out, "graspbag.Hypotheses")
    text = json.dumps(records)
    assert "null" not in text
    for r in records:
        assert r["stamp"]["sec"] * 10**9 + r["stamp"]["nsec"] == r["stamp_ns"]
        valid = [h for h in r["hypotheses"] if h["valid"]]
        assert ("top" in r) == bool(r["hypotheses"] and r["hypotheses"][0]["valid"])
        assert all("grasp" in h and "reason" not in h for h in valid)
        assert all("reason" in h for h in r["hypotheses"] if not h["valid"])


def test_the_layout_shows_every_camera_with_its_overlays(tmp_path: Path, tiny_model: Path) -> None:
    out, layout = tmp_path / "run.mcap", tmp_path / "run.layout.json"
    result = CliRunner().invoke(
        cli, ["run", str(FIXTURE), "-o", str(out), "--model", str(tiny_model), "--layout", str(layout)]
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(layout.read_text())
    assert set(doc) == {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"}
    from graspbag.io.recordings import open_recording

    with open_recording(out) as rec:
        topics = {s.channel.topic for s in rec.topics()}
    images = {k: v for k, v in doc["configById"].items() if k.startswith("Image!")}
    assert {v["imageMode"]["imageTopic"] for v in images.values()} == {"/cam/raw", "/cam/compressed"}
    for v in images.values():
        mode = v["imageMode"]
        assert set(mode["annotations"]) <= topics and mode["overlayTopics"][0]["topic"] in topics
    plot = doc["configById"]["Plot!graspbag-latency"]
    assert {p["value"] for p in plot["paths"]} == {
        f"/graspbag/latency.{s}_ms" for s in ("decode", "preprocess", "inference", "ranking", "write")
    }
    assert doc["configById"]["RawMessages!graspbag-hypotheses"]["topicPath"] in topics

    def leaves(node: Any) -> set[str]:
        return {node} if isinstance(node, str) else leaves(node["first"]) | leaves(node["second"])

    assert leaves(doc["layout"]) == set(doc["configById"])
    again = CliRunner().invoke(cli, ["layout", str(out), "-o", str(tmp_path / "again.json")])
    assert again.exit_code == 0 and json.loads((tmp_path / "again.json").read_text()) == doc
    # The layout shipped with the package is the one for the shipped fixture.
    assert json.loads(SHIPPED_LAYOUT.read_text()) == layout_of_output(out)


def test_preview_draws_the_annotations(tmp_path: Path, tiny_model: Path) -> None:
    out, sheet = tmp_path / "run.mcap", tmp_path / "sheet.png"
    assert (
        CliRunner().invoke(cli, ["run", str(FIXTURE), "-o", str(out), "--model", str(tiny_model)]).exit_code
        == 0
    )
    result = CliRunner().invoke(
        cli,
        [
            "preview",
            str(out),
            "-o",
            str(sheet),
            "--every",
            "2",
            "--topic",
            "/cam/compressed",
            "--columns",
            "3",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "wrote" in result.output and "3 frames" in result.output
    img = cv2.imread(str(sheet))
    assert img is not None and img.shape[1] == 3 * 320
    from graspbag.io.recordings import open_recording
    from graspbag.review.preview import collect_tiles

    tiles = collect_tiles(out, ["/cam/compressed"], every=2)
    with open_recording(FIXTURE) as rec:
        from graspbag.io.images import to_frame

        originals = {
            f.stamp_ns: f.rgb[:, :, ::-1]
            for f in (to_frame(m, rec.deserialise(m)) for m in rec.messages(["/cam/compressed"]))
        }
    for tile in tiles:
        original = originals[tile.stamp_ns]
        # The status line's box (black at 60 %) darkens the top-left corner, with white text on it.
        box, under = tile.image[6:14, 6:100].astype(float), original[6:14, 6:100].astype(float)
        assert box.mean() < 0.7 * under.mean() and (tile.image[4:18, 4:200] > 200).any()
        assert (tile.image != original).any()
    refused = CliRunner().invoke(cli, ["preview", str(FIXTURE), "-o", str(tmp_path / "x.png")])
    assert refused.exit_code == 1 and "no graspbag.overlays metadata" in refused.output


def test_preview_matches_the_image_panels_geometry() -> None:
    """A LINE_LOOP around pixels (2..7, 3..8), pixel centres at integers in graspbag = +0.5 in Foxglove."""
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

    from graspbag.io.annotate import CYAN, line_loop
    from graspbag.review.preview import draw_annotations

    ann = ImageAnnotations(points=[line_loop([(2, 3), (7, 3), (7, 8), (2, 8)], CYAN, 0, 1.0)])
    out = draw_annotations(np.zeros((12, 12, 3), np.uint8), [ann])
    drawn = out.max(axis=2) > 100
    ys, xs = np.nonzero(drawn)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (2, 7, 3, 8)
    assert not drawn[5, 5]  # the inside stays empty


CONTROLS = ROOT / "tests" / "foxglove" / "controls"
EXPECTED = json.loads((CONTROLS / "expected.json").read_text())


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_the_check_refuses_and_accepts_as_the_viewer_does(name: str) -> None:
    """One control file per rule of the viewer's decoding (tests/foxglove/make_controls.py), each
    refused or accepted by the check as Lichtblick's parseChannel and MCAP player do."""
    expected = EXPECTED[name]
    done = viewer_process(CONTROLS / name, timeout=60)
    [report] = [json.loads(line) for line in done.stdout.splitlines()]
    if expected["viewer"] == "accepts":
        assert done.returncode == 0 and report["refused"] == {} and report["undecodable"] == 0, report
        assert report["indexed"] is not expected.get("streamed", False)
    else:
        assert done.returncode == 1, report
        assert expected["because"] in json.dumps(report), report


def test_the_controls_are_what_their_generator_makes(tmp_path: Path) -> None:
    """The committed control files hold what make_controls.py writes (same records, message for message)."""
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    from tests.foxglove.make_controls import make_all

    def records(path: Path) -> list[tuple[object, ...]]:
        # Schemas by name and encoding (a protobuf descriptor's bytes follow the installed package's
        # version), channels by topic and encoding, messages byte for byte.
        out: list[tuple[object, ...]] = []
        with path.open("rb") as f:
            for r in StreamReader(f).records:
                if isinstance(r, Schema):
                    out.append(("Schema", r.name, r.encoding))
                elif isinstance(r, Channel):
                    out.append(("Channel", r.topic, r.message_encoding))
                elif isinstance(r, Message):
                    out.append(("Message", r.log_time, bytes(r.data)))
        return out

    for made in make_all(tmp_path):
        assert records(made) == records(CONTROLS / made.name), made.name
    assert {p.name for p in CONTROLS.glob("*.mcap")} == set(EXPECTED)


#: the keys of Lichtblick's ImageModeConfig (packages/suite-base/src/panels/ThreeDeeRender/IRenderer.ts)
LICHTBLICK_IMAGE_MODE = {
    "imageTopic", "calibrationTopic", "annotations", "synchronize", "rotation", "brightness", "contrast",
    "flipHorizontal", "flipVertical", "minValue", "maxValue", "colorMode", "flatColor", "gradient",
    "colorMap", "explicitAlpha",
}  # fmt: skip


def test_the_lichtblick_layout_shows_the_heatmap_in_its_own_panel(tmp_path: Path, tiny_model: Path) -> None:
    out, layout = tmp_path / "run.mcap", tmp_path / "lichtblick.json"
    args = ["run", str(FIXTURE), "-o", str(out), "--model", str(tiny_model), "--layout", str(layout)]
    result = CliRunner().invoke(cli, [*args, "--viewer", "lichtblick"])
    assert result.exit_code == 0, result.output
    assert "a Lichtblick layout" in result.output
    doc = json.loads(layout.read_text())
    images = {k: v["imageMode"] for k, v in doc["configById"].items() if k.startswith("Image!")}
    assert all(set(mode) <= LICHTBLICK_IMAGE_MODE for mode in images.values()), images
    shown = sorted(mode["imageTopic"] for mode in images.values())
    assert shown == sorted(
        ["/cam/raw", "/cam/compressed", "/graspbag/cam/raw/heatmap", "/graspbag/cam/compressed/heatmap"]
    )
    for mode in images.values():  # the camera and its heatmap carry the same annotations
        camera = mode["imageTopic"].removeprefix("/graspbag").removesuffix("/heatmap")
        assert mode["annotations"] == {f"/graspbag{camera}/annotations": {"visible": True}}

    def leaves(node: Any) -> set[str]:
        return {node} if isinstance(node, str) else leaves(node["first"]) | leaves(node["second"])

    assert leaves(doc["layout"]) == set(doc["configById"])
    foxglove = CliRunner().invoke(cli, ["layout", str(out), "-o", str(tmp_path / "f.json")])
    assert foxglove.exit_code == 0
    assert "overlayTopics" in (tmp_path / "f.json").read_text() and "overlayTopics" not in layout.read_text()


@pytest.mark.parametrize("keep", [2, 0])
def test_only_the_top_few_hypotheses_are_labelled(keep: int, tmp_path: Path) -> None:
    """At M x N hypotheses (the demo model at x4: 20) the annotations label the first ``--labels`` drawn ones and draw the
    rest thinner and unlabelled; the hypotheses topic keeps every one."""
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

    from graspbag.io.recordings import open_recording

    out = tmp_path / "run.mcap"
    args = ["run", str(FIXTURE), "-o", str(out), "--device", "cpu", "--tta", "4", "--labels", str(keep)]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    with open_recording(out) as rec:
        annotations = [
            ImageAnnotations.FromString(m.data)
            for m in rec.messages()
            if m.channel.topic.endswith("/annotations")
        ]
        hypotheses = [json.loads(m.data) for m in rec.messages() if m.channel.topic.endswith("/hypotheses")]
    assert annotations and len(annotations) == len(hypotheses)
    crowded = 0
    for ann, hyp in zip(annotations, hypotheses, strict=True):
        valid = [h for h in hyp["hypotheses"] if "grasp" in h]  # the ones with a rectangle to draw
        status = ann.texts[-1].text
        labels = [t.text for t in ann.texts[:-1]]
        assert len(labels) == min(keep, len(valid)) and all(t.startswith("#") for t in labels)
        loops = [p for p in ann.points if p.type == p.LINE_LOOP]
        assert len(loops) >= len(valid)  # every valid hypothesis drawn, labelled or not
        if len(valid) > max(keep, 1):
            crowded += 1
            assert ("top 2 captioned" if keep else "none captioned") in status
            assert sorted({round(p.thickness, 2) for p in loops}) == ([0.5, 1.0, 3.0] if keep else [0.5, 3.0])
    assert crowded  # the demo model at x4 gives frames with more valid hypotheses than labels
