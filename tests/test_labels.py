"""Labelled recordings: ground truth carried through ``graspbag run``, every labelled frame scored under
the rectangle metric as ``evaluate`` scores it, and the accuracy read back by evaluate, the fleet report,
compare, preview and info; bad labels counted, never a traceback."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from graspbag.core.grasp import Grasp
from graspbag.io.labels import ROS_LABELS, ROS_LABELS_MSG
from graspbag.io.outputs import HYPOTHESES, records
from tests.helpers import graspbag_run, invoke, viewer
from tests.hostile import PERIOD, T0, ros_image

FRAMES = 6


def _frames(path: Path) -> dict[int, dict[str, Any]]:
    return {int(r["stamp_ns"]): r for _, _, r in records(path, HYPOTHESES)}


@pytest.mark.parametrize(("tta", "jpeg"), [("1", False), ("2", False), ("1", True)])
def test_run_scores_a_converted_cornell_set_as_evaluate_does(
    cornell_sample: Path, tmp_path: Path, tta: str, jpeg: bool
) -> None:
    """The real sample through convert → run → evaluate OUT.mcap: frame for frame the verdicts of
    evaluate on the converted set, with the same model and inference; converted to JPEG, with
    ``--full-decode`` (evaluate decodes images at full size)."""
    converted = tmp_path / "cornell.mcap"
    as_jpeg = ("--jpeg", "90") if jpeg else ()
    assert invoke("convert", "cornell", cornell_sample, "-o", converted, *as_jpeg).exit_code == 0
    out = tmp_path / "run.mcap"
    full = ("--full-decode",) if jpeg else ()
    result, summary = graspbag_run(
        converted, out, "demo", "--precision", "fp32", "--tta", tta, "--batch-size", "8", *full
    )
    assert result.exit_code == 0, result.output
    assert summary["label_topics"] == ["/cornell/labels"] and summary["label_problems"] == {}
    import torch

    from graspbag.datasets.cornell_mcap import load_dataset
    from graspbag.model.checkpoint import load_checkpoint
    from graspbag.model.inference import Predictor
    from graspbag.model.shipped import resolve_model
    from graspbag.review.evaluation import evaluate_model, summarise

    ckpt = load_checkpoint(resolve_model("demo"))
    predictor = Predictor(ckpt.build_for("fp32"), torch.device("cpu"), "fp32", ckpt.ranking(_ranking()))
    samples = load_dataset(converted).samples
    assert samples[0].read_png()[:2] == (b"\xff\xd8" if jpeg else b"\x89P")  # what convert wrote
    want = evaluate_model(predictor, samples, ckpt.preprocess(), 8, tta=int(tta), tta_pool=True)
    got = [r["labels"] for _, r in sorted(_frames(out).items())]
    assert len(got) == len(want) == 50
    assert [g["top1_correct"] for g in got] == [bool(w.correct[0] and w.hypotheses[0].valid) for w in want]
    assert [g["any_correct"] for g in got] == [any(w.correct) for w in want]
    fold = summarise(0, want)
    acc = summary["accuracy"]
    assert acc["labelled_frames"] == 50
    assert acc["top1"] == round(fold.top1, 4) and acc["upper"] == round(fold.upper, 4)
    assert acc["lower"] == round(fold.lower, 4)
    # evaluate OUT.mcap scores what the run wrote, without running again: the same figures.
    report = tmp_path / "scored.json"
    scored = invoke("evaluate", out, "--json", report)
    assert scored.exit_code == 0, scored.output
    assert json.loads(report.read_text())["accuracy"] == acc


def _ranking() -> Any:
    from graspbag.core.ranking import RankingConfig

    return RankingConfig()


def _write_bag(path: Path, kind: str, labels: list[tuple[str, int, list[float]]]) -> Path:
    """FRAMES camera images and label messages ``(image topic, stamp, 8 x K corner numbers)``, written
    by rosbags with the label type's definition in the bag."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(ROS_LABELS_MSG, ROS_LABELS))
    Labels, Time = ts.types[ROS_LABELS], ts.types["builtin_interfaces/msg/Time"]
    serialise = ts.serialize_ros1 if kind == "ros1" else ts.serialize_cdr
    if kind == "ros1":
        from rosbags.rosbag1 import Writer as Ros1Writer

        writer: Any = Ros1Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Ros2Writer

        writer = Ros2Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3)
    with writer as w:
        cam = w.add_connection("/camera/image", "sensor_msgs/msg/Image", typestore=ts)
        lab = w.add_connection("/camera/grasp_labels", ROS_LABELS, typestore=ts)
        for i in range(FRAMES):
            t = T0 + i * PERIOD
            msg = ros_image(ts, i, t, **({"seq": i} if kind == "ros1" else {}))
            w.write(cam, t, serialise(msg, "sensor_msgs/msg/Image"))
        for k, (topic, stamp, corners) in enumerate(labels):
            sec, nsec = divmod(stamp, 10**9)
            label = Labels(
                image_topic=topic,
                stamp=Time(sec=sec, nanosec=nsec),
                positives=np.array(corners, dtype=np.float64),
                negatives=np.zeros(0),
            )
            w.write(lab, T0 + 10 * PERIOD + k, serialise(label, ROS_LABELS))
    return path


@pytest.fixture(scope="module")
def plain_tops(tmp_path_factory: pytest.TempPathFactory) -> dict[int, Any]:
    """Each frame's top-ranked hypothesis without labels (what the labels below are made from)."""
    d = tmp_path_factory.mktemp("plain")
    bag = _write_bag(d / "plain.bag", "ros1", [])
    result, _ = graspbag_run(bag, d / "plain.mcap", "demo", "--precision", "fp32")
    assert result.exit_code == 0, result.output
    return {stamp: r["hypotheses"][0] for stamp, r in _frames(d / "plain.mcap").items()}


def _corners_of(h: dict[str, Any]) -> list[float]:
    g = h["grasp"]
    return Grasp(g["x_px"], g["y_px"], g["theta_rad"], g["h_px"], g["w_px"]).corners().reshape(-1).tolist()


FAR = [1.0, 1.0, 3.0, 1.0, 3.0, 2.0, 1.0, 2.0]  #: a tiny rectangle in a corner: no hypothesis matches it


@pytest.mark.parametrize("kind", ["ros1", "ros2"])
def test_a_labelled_bag_is_scored(kind: str, tmp_path: Path, plain_tops: dict[int, Any]) -> None:
    stamps = sorted(plain_tops)
    right = [s for s in stamps if plain_tops[s]["valid"]][:2]
    assert right, "the demo model gave no valid top-1 on these frames"
    wrong = [s for s in stamps if s not in right][:2]
    nan = [float("nan")] * 8
    outside = [500.0, 500.0, 520.0, 500.0, 520.0, 510.0, 500.0, 510.0]  # the images are 64 x 48
    labels = [("/camera/image", s, _corners_of(plain_tops[s])) for s in right]
    labels += [("/camera/image", s, FAR) for s in wrong]
    labels += [
        ("/camera/image", stamps[-1], nan + outside),  # nothing left to score against: counted, wrong
        ("/camera/image", T0 + 99 * PERIOD, FAR),  # no frame has this stamp
        ("/other/camera", stamps[0], FAR),  # not a topic this run reads
    ]
    bag = _write_bag(tmp_path / ("labelled.bag" if kind == "ros1" else "labelled"), kind, labels)
    info = invoke("info", bag)
    assert "labels on /camera/grasp_labels: 6 frames of /camera/image" in info.output
    out = tmp_path / "scored.mcap"
    result, summary = graspbag_run(bag, out, "demo", "--precision", "fp32")
    assert result.exit_code == 0, result.output
    frames = _frames(out)
    for s in right:
        assert frames[s]["labels"]["top1_correct"] and frames[s]["labels"]["best_iou"] > 0.99
        assert frames[s]["hypotheses"][0]["correct"]
    for s in [*wrong, stamps[-1]]:
        assert not frames[s]["labels"]["top1_correct"]
    assert frames[stamps[-1]]["labels"]["rectangles"] == 0
    unlabelled = [s for s in stamps if s not in (*right, *wrong, stamps[-1])]
    assert all("labels" not in frames[s] and "correct" not in frames[s]["hypotheses"][0] for s in unlabelled)
    acc = summary["accuracy"]
    assert acc["labelled_frames"] == len(right) + len(wrong) + 1 and acc["top1_correct"] == len(right)
    problems = {k: v["count"] for k, v in summary["label_problems"].items()}
    assert problems == {
        "rectangles with a non-finite corner (left out)": 1,
        "rectangles wholly outside their image (left out)": 1,
        "labels whose stamp matches no processed frame (none has it, or it failed)": 1,
        "labels for an image topic this run does not process": 1,
    }
    assert "labelled frames: 5" in result.output and "labels: 1 rectangles with a non-finite" in result.output
    # The labels travel with the images, and the viewer decodes everything, ground truth included.
    from graspbag.io.recordings import open_recording

    with open_recording(out) as rec:
        counts = {s.channel.topic: s.count for s in rec.topics()}
    assert counts["/camera/grasp_labels"] == len(labels)
    viewer(out)
    scored = invoke("evaluate", out)
    assert scored.exit_code == 0 and f"| **all** | {acc['labelled_frames']} |" in scored.output


def test_labels_in_the_fleet_report_compare_and_preview(tmp_path: Path, plain_tops: dict[int, Any]) -> None:
    stamps = sorted(plain_tops)
    good = [s for s in stamps if plain_tops[s]["valid"]][:1]
    labels = [("/camera/image", s, _corners_of(plain_tops[s])) for s in good]
    labels += [("/camera/image", s, FAR) for s in stamps if s not in good]
    logs = tmp_path / "logs"
    logs.mkdir()
    _write_bag(logs / "a.bag", "ros1", labels)
    _write_bag(logs / "b", "ros2", labels)
    out = tmp_path / "fleet"
    result = invoke("run", logs, "-o", out, "--model", "demo", "--device", "cpu", "--precision", "fp32")
    assert result.exit_code == 0, result.output
    entries = {e["recording"]: e for e in json.loads((out / "fleet.json").read_text())["recordings"]}
    assert {e["accuracy"]["labelled_frames"] for e in entries.values()} == {FRAMES}
    report = (out / "fleet.md").read_text()
    assert f"| **all** | {2 * FRAMES} | {100 * len(good) / FRAMES:.1f} % |" in report
    # compare: both sides against the labels, and which frames only one side got right
    a, b = out / "a.graspbag.mcap", out / "b.graspbag.mcap"
    compared = tmp_path / "c.json"
    assert invoke("compare", a, a, "--json", compared).exit_code == 0
    acc = json.loads(compared.read_text())["accuracy"]
    assert (
        acc["base"]
        == acc["new"]
        == {"labelled_frames": FRAMES, "top1_correct": len(good), "top1": round(len(good) / FRAMES, 4)}
    )
    assert acc["right_only_in_base"] == acc["right_only_in_new"] == 0
    # preview marks the frames judged wrong
    from graspbag.review.preview import collect_tiles

    tiles = collect_tiles(b)
    assert [t.top1_correct for t in tiles] == [t.stamp_ns in good for t in tiles]


def test_an_output_without_labels_is_a_usage_error_for_evaluate(tmp_path: Path, tiny_model: Path) -> None:
    bag = _write_bag(tmp_path / "none.bag", "ros1", [])
    out = tmp_path / "o.mcap"
    assert graspbag_run(bag, out, tiny_model)[0].exit_code == 0
    result = invoke("evaluate", out)
    assert result.exit_code == 2 and "no frame of this output is labelled" in result.output


@pytest.mark.parametrize(("copy", "kept"), [("all", True), ("images", False), ("none", False)])
def test_copy_all_gives_the_whole_recording(tmp_path: Path, tiny_model: Path, copy: str, kept: bool) -> None:
    from graspbag.io.recordings import open_recording
    from tests.helpers import FIXTURES

    out = tmp_path / f"{copy}.mcap"
    result, summary = graspbag_run(FIXTURES / "ros1.bag", out, tiny_model, "--copy", copy)
    assert result.exit_code == 0, result.output
    with open_recording(out) as rec:
        counts = {s.channel.topic: s.count for s in rec.topics()}
    assert (counts.get("/robot/status") == 6) is kept and (
        summary["copied_topics"] == ["/robot/status"]
    ) is kept
    assert ("/camera/rgb/image_raw" in counts) is (copy != "none")
    if kept:
        viewer(out)  # the whole recording plus the annotations, as the viewer decodes it


def test_copy_and_its_older_spelling_exclude_each_other(tmp_path: Path, tiny_model: Path) -> None:
    from tests.helpers import FIXTURES

    result, _ = graspbag_run(
        FIXTURES / "ros1.bag", tmp_path / "o.mcap", tiny_model, "--copy", "all", "--no-copy-input"
    )
    assert result.exit_code == 2 and "--copy" in result.output


_json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=5),
    max_leaves=20,
)
_label_like = st.fixed_dictionaries(
    {},
    optional={
        "image_topic": st.one_of(st.just("/cam"), _json_values),
        "stamp_ns": st.one_of(st.integers(-5, 2**64), _json_values),
        "positives": st.one_of(
            st.lists(
                st.fixed_dictionaries(
                    {
                        "corners": st.lists(
                            st.fixed_dictionaries({"x": _json_values, "y": _json_values}), max_size=5
                        )
                    }
                ),
                max_size=3,
            ),
            _json_values,
        ),
        "negatives": _json_values,
    },
)


@settings(max_examples=300, deadline=None)
@given(
    st.one_of(
        _label_like.map(lambda d: json.dumps(d).encode()),
        st.binary(max_size=64),
        st.sampled_from([b"[" * 100_000 + b"]" * 100_000, b'{"positives": [{"corners": [{"x": 1e999}]}]}']),
        st.just(json.dumps({"positives": [{"corners": [{"x": 10**400, "y": 0}] * 4}]}).encode()),
    )
)
def test_any_label_message_is_a_label_or_a_counted_problem(data: bytes) -> None:
    """Whatever a label topic holds, reading it never raises: a label, or one counted problem."""
    from graspbag.io.labels import GRASP_LABELS, LabelProblems, parse_label
    from graspbag.io.records import Channel, RawMessage

    channel = Channel("/labels", GRASP_LABELS, "json", "jsonschema")
    problems = LabelProblems()
    found = parse_label(RawMessage(channel, T0, data), "/cam", problems)
    if found is None:
        assert sum(problems.counts.values()) == 1
    else:
        assert found.positives.shape[1:] == (4, 2) and np.isfinite(found.positives).all()
        assert 0 <= found.stamp_ns < 2**63
