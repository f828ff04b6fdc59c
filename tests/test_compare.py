"""graspbag compare and baseline: model against model on the same recordings, and the regression gate."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner
from graspbag.cli.main import cli

from graspbag.io.choices import Heatmaps
from graspbag.review.compare import compare, load_sides
from tests.helpers import FIXTURES, graspbag_run, invoke, viewer

BASELINES = FIXTURES / "baselines"  #: the reference's top-1 (tests/writer_reference.py checks them)


def shipped_run(fixture: str, out: Path, *extra: str) -> Path:
    """The shipped model at fp32 on one fixture (the precision the baselines were written at)."""
    result, _ = graspbag_run(FIXTURES / fixture, out, "demo", "--precision", "fp32", *extra)
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def two_scores(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("scores")
    template = shipped_run("foxglove_protobuf.mcap", d / "template.mcap")
    nll = shipped_run("foxglove_protobuf.mcap", d / "nll.mcap", "--score", "nll")
    return template, nll


def test_an_output_compared_with_itself_agrees(two_scores: tuple[Path, Path], tmp_path: Path) -> None:
    a, _ = two_scores
    result = invoke(
        "compare",
        str(a),
        str(a),
        "--min-agreement",
        "1",
        "--max-flips",
        "0",
        "--max-slowdown",
        "1.0",
        "--json",
        str(tmp_path / "r.json"),
    )
    assert result.exit_code == 0, result.output
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["overall"]["top1_agreement"] == 1.0 and r["overall"]["flips"]["total"] == 0
    assert r["overall"]["frames"] == {
        "base": 12,
        "new": 12,
        "paired": 12,
        "only_in_base": 0,
        "only_in_new": 0,
    }
    assert r["overall"]["iou"]["p5"] == 1.0 and r["disagreements"] == [] and r["metadata_differences"] == {}
    assert r["overall"]["latency_ms"]["p50_ratio"]["total"] == 1.0


def test_two_rankings_disagree_and_the_difference_is_named(
    two_scores: tuple[Path, Path], tmp_path: Path
) -> None:
    template, nll = two_scores
    report, md = tmp_path / "r.json", tmp_path / "r.md"
    result = CliRunner().invoke(
        cli,
        [
            "compare",
            str(template),
            str(nll),
            "--min-agreement",
            "0.99",
            "--json",
            str(report),
            "--markdown",
            str(md),
        ],
    )
    assert result.exit_code == 1
    assert "gate failed: --min-agreement 0.99: top-1 agreement is" in result.output
    r = json.loads(report.read_text())
    assert r["overall"]["top1_agreement"] < 1
    assert r["metadata_differences"]["nll.mcap"]["ranking.score"] == ["template", "nll"]
    listed = {(d["topic"], d["stamp_ns"]) for d in r["disagreements"]}
    assert len(listed) == 12 - r["overall"]["top1_agree"] > 0
    text = md.read_text()
    assert "ranking.score" in text and "Disagreements" in text and "r.png" in text
    assert (tmp_path / "r.png").stat().st_size > 1000


def test_frames_missing_from_new_count_against_agreement(
    two_scores: tuple[Path, Path], tmp_path: Path
) -> None:
    a, _ = two_scores
    base, new = load_sides(a), load_sides(a)
    dropped = sorted(new[0].frames)[:3]
    for key in dropped:
        del new[0].frames[key]
    c = compare(base, new)
    assert c.overall.only_base == 3 and c.overall.paired == 9
    assert c.overall.agreement == pytest.approx(9 / 12)
    assert [d.kind for d in c.disagreements] == ["missing"] * 3
    from graspbag.review.compare import Gates

    assert Gates(min_agreement=0.9).failures(c) and not Gates(min_agreement=0.75).failures(c)


def test_the_diff_mcap_decodes_in_the_viewer(two_scores: tuple[Path, Path], tmp_path: Path) -> None:
    template, nll = two_scores
    diff = tmp_path / "diff.mcap"
    assert CliRunner().invoke(cli, ["compare", str(template), str(nll), "--mcap", str(diff)]).exit_code == 0
    [report] = viewer(diff)
    assert report["undecodable"] == 0 and report["unpaired"] == 0 and report["annotations"] >= 12
    c = compare(load_sides(template), load_sides(nll))
    assert report["channels"]["/graspbag/compare/disagreements (graspbag.CompareDisagreement, json)"] == len(
        c.disagreements
    )


def test_directories_pair_by_relative_path(two_scores: tuple[Path, Path], tmp_path: Path) -> None:
    template, nll = two_scores
    for side, src in (("a", template), ("b", nll)):
        for sub in ("day1", "day2"):
            (tmp_path / side / sub).mkdir(parents=True)
            shutil.copy(src if sub == "day1" else template, tmp_path / side / sub / "run1.graspbag.mcap")
    c = compare(load_sides(tmp_path / "a"), load_sides(tmp_path / "b"))
    assert set(c.recordings) == {"day1/run1.graspbag.mcap", "day2/run1.graspbag.mcap"}
    assert c.recordings["day2/run1.graspbag.mcap"].agreement == 1.0
    assert c.recordings["day1/run1.graspbag.mcap"].agreement < 1.0
    assert set(c.metadata) == {"day1/run1.graspbag.mcap"}


def test_a_baseline_gates_without_latency(two_scores: tuple[Path, Path], tmp_path: Path) -> None:
    a, _ = two_scores
    baseline = tmp_path / "b.json"
    assert invoke("baseline", str(a), "-o", str(baseline)).exit_code == 0
    doc = json.loads(baseline.read_text())
    assert len(baseline.read_bytes()) < 3000  # a few kB per hundred frames: here 12
    assert sum(len(rows) for rows in doc["recordings"][0]["topics"].values()) == 12
    again = tmp_path / "again.json"
    invoke("baseline", str(a), "-o", str(again))
    assert again.read_bytes() == baseline.read_bytes()  # stable
    ok = invoke("compare", str(baseline), str(a), "--min-agreement", "1", "--max-flips", "0")
    assert ok.exit_code == 0, ok.output
    slow = CliRunner().invoke(cli, ["compare", str(baseline), str(a), "--max-slowdown", "1.25"])
    assert slow.exit_code == 1 and "a baseline has none" in slow.output


@pytest.mark.parametrize(
    "options",
    [
        ["--io-threads", "2"],
        ["--compression", "lz4"],
        ["--compression", "none", "--io-threads", "3"],
        ["--heatmaps", "top"],
    ],
    ids=lambda o: " ".join(o),
)
def test_output_stage_options_leave_the_hypotheses_unchanged(options: list[str], tmp_path: Path) -> None:
    """Against the committed baseline of the shipped fixture (the writer's output before these options)."""
    out = shipped_run("foxglove_protobuf.mcap", tmp_path / "out.mcap", *options)
    result = invoke(
        "compare",
        str(BASELINES / "foxglove_protobuf.json"),
        str(out),
        "--min-agreement",
        "1",
        "--max-flips",
        "0",
    )
    assert result.exit_code == 0, result.output
    from graspbag.io.recordings import open_recording

    with open_recording(out) as rec:
        counts = {s.channel.topic: s.count for s in rec.topics()}
    assert counts["/graspbag/cam/raw/heatmap"] == counts["/graspbag/cam/raw/hypotheses"] == 6


def test_no_heatmaps_and_the_cpu_breakdown(tmp_path: Path) -> None:
    from graspbag.run.config import RunConfig
    from graspbag.run.pipeline import run
    from graspbag.run.sinks import CPU_STAGES

    summary = run(
        RunConfig(
            FIXTURES / "foxglove_protobuf.mcap", tmp_path / "o.mcap", device="cpu", heatmaps=Heatmaps.NONE
        )
    )
    from graspbag.io.recordings import open_recording

    with open_recording(tmp_path / "o.mcap") as rec:
        topics = {s.channel.topic for s in rec.topics()}
    assert not any(t.endswith("/heatmap") for t in topics) and "/graspbag/cam/raw/annotations" in topics
    assert set(summary.cpu_ms_per_frame) == set(CPU_STAGES)
    assert summary.cpu_ms_per_frame["heatmap_render"] == 0.0 and summary.cpu_ms_per_frame["ranking"] > 0
    assert all(v >= 0 for v in summary.cpu_ms_per_frame.values())
