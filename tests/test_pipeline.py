"""The run path's pieces on their own: crops, output names, the byte budget, the cancel token, option
validation, image-topic selection and the output-path checks."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from graspbag.datasets.preprocess import PreprocessConfig
from graspbag.errors import ConfigError, OutputError
from graspbag.io.outputs import OutputNames
from graspbag.io.recordings import open_recording
from graspbag.run.cancel import Cancel
from graspbag.run.config import RunConfig
from graspbag.run.inputs import image_topics
from graspbag.run.paths import check_output_path
from graspbag.run.reader import ByteBudget

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def test_the_crop_is_centred_and_scales_with_the_image_height() -> None:
    """Pixel centres at integers: the crop's outer edges (x0 - 0.5 .. x0 + side - 0.5) map to the
    network input's (-0.5 .. S - 0.5), and the image centre to the input's centre (the preprocessing
    that training, evaluation and runs share)."""
    pre, small = PreprocessConfig(350, 256, 128), PreprocessConfig(350, 128, 64)
    t = pre.to_input(640, 480)
    edges = np.array([[144.5, 64.5], [494.5, 414.5], [319.5, 239.5]])  # x0 = (640-350)/2, y0 = (480-350)/2
    assert np.allclose(t.apply(edges), [[-0.5, -0.5], [255.5, 255.5], [127.5, 127.5]], atol=1e-9)
    tall = pre.to_input(1280, 960)  # twice the rows: a 700 px crop
    assert np.allclose(
        tall.apply(np.array([[289.5, 129.5], [989.5, 829.5]])), [[-0.5, -0.5], [255.5, 255.5]], atol=1e-9
    )
    roi = small.to_input(640, 480, roi=(10, 20, 64))
    assert np.allclose(
        roi.apply(np.array([[9.5, 19.5], [73.5, 83.5]])), [[-0.5, -0.5], [127.5, 127.5]], atol=1e-9
    )
    tiny = PreprocessConfig(350, 64, 32).to_input(3, 1)
    assert np.isfinite(tiny.matrix).all()  # a 1-row image still gives a usable crop (side 1)


def test_output_names_never_collide() -> None:
    names = OutputNames(["/cam", "cam", "/graspbag/errors", "/input/graspbag/errors"])
    prefixes = names.prefixes
    assert prefixes["/cam"] == "/graspbag/cam" and prefixes["cam"] == "/graspbag/cam~2"
    outputs = {names.topic(t, s) for t in prefixes for s in ("annotations", "heatmap", "hypotheses")}
    assert len(outputs) == 12 and not outputs & {"/graspbag/latency", "/graspbag/errors"}
    copies = names.copies
    assert copies["/cam"] == "/cam" and copies["cam"] == "cam"
    assert copies["/graspbag/errors"] not in outputs | {"/graspbag/errors", "/input/graspbag/errors"}
    assert len(set(copies.values())) == 4
    assert names.overlays()["/graspbag/cam~2/annotations"] == "cam"


def test_the_byte_budget_holds_the_reader_until_frames_are_written() -> None:
    budget, cancel = ByteBudget(100), Cancel()
    assert budget.acquire(60, cancel) and budget.acquire(40, cancel)
    got: list[bool] = []
    waiter = threading.Thread(target=lambda: got.append(budget.acquire(30, cancel)))
    waiter.start()
    deadline = time.monotonic() + 60
    while not budget.waiting:  # over budget: it waits (until something is released)
        assert waiter.is_alive() and time.monotonic() < deadline, "the reader was not held"
        time.sleep(0.001)
    assert not got
    budget.release(60)
    waiter.join(5)
    assert got == [True] and budget.used == 70 and budget.peak == 100
    budget.release(70)
    assert budget.acquire(500, cancel)  # one frame larger than the budget passes alone
    blocked: list[bool] = []
    t = threading.Thread(target=lambda: blocked.append(budget.acquire(1, cancel)))
    t.start()
    cancel.cancel()
    t.join(5)
    assert blocked == [False]  # a cancel releases a waiting reader


def test_the_cancel_token_escalates() -> None:
    c = Cancel()
    assert not c.cancelled and not c.aborted
    c.cancel("interrupted by SIGINT")
    assert c.cancelled and not c.aborted and c.reason == "interrupted by SIGINT"
    c.abort("aborted by a second SIGTERM")
    assert c.aborted and c.reason == "interrupted by SIGINT"  # the first reason is kept


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"output": Path("")}, "the output path is empty"),
        ({"batch_size": 0}, "--batch-size must be >= 1"),
        ({"roi": (0, 0, 1)}, "SIDE >= 2"),
        ({"start_ns": -1}, "--start is outside"),
        ({"start_ns": 5, "end_ns": 5}, "must be before --end"),
        ({"heatmaps": "some"}, "--heatmaps 'some'"),
        ({"compression": "bz2"}, "--compression 'bz2'"),
        ({"io_threads": 0}, "--io-threads must be >= 1"),
    ],
)
def test_run_options_are_validated(kwargs: dict[str, object], message: str) -> None:
    base: dict[str, object] = {"input": FIXTURES / "ros1.bag", "output": Path("o.mcap")}
    with pytest.raises(ConfigError, match=message):
        RunConfig(**{**base, **kwargs})  # type: ignore[arg-type]


def test_image_topics_leave_out_graspbags_own_unless_named() -> None:
    with open_recording(FIXTURES / "ros1.bag") as rec:
        assert image_topics(rec, ()) == ["/camera/rgb/image_raw", "/camera/rgb/image_raw/compressed"]
        assert image_topics(rec, ("/camera/rgb/image_raw", "/camera/rgb/image_raw")) == [
            "/camera/rgb/image_raw"
        ]


def test_an_output_hard_linked_to_an_input_is_refused(tmp_path: Path) -> None:
    src = tmp_path / "in.mcap"
    src.write_bytes(b"x")
    os.link(src, tmp_path / "same.mcap")
    with pytest.raises(OutputError, match="which this run reads"):
        check_output_path(tmp_path / "same.mcap", True, [src])
    check_output_path(tmp_path / "new" / "out.mcap", False, [src])  # a new directory is fine
    assert (tmp_path / "new").is_dir() and not list((tmp_path / "new").iterdir())  # the probe is gone
