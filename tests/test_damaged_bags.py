"""Damaged bags are salvaged like damaged MCAP files: a ROS 1 bag cut short (no index) or with a broken
chunk is read by walking its records, a ROS 2 bag's truncated MCAP storage goes through graspbag's own
scanner; every intact message is kept, the loss reported, exit 3."""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import pytest

from tests import hostile
from tests.helpers import FIXTURES, graspbag_run, viewer


def _chunks(path: Path) -> list[tuple[int, int]]:
    """(byte position, messages) of every chunk, from rosbags' reading of the intact bag."""
    from rosbags.rosbag1 import Reader

    reader = Reader(path)
    reader.open()
    try:
        return [(c.pos, sum(c.connection_counts.values())) for c in reader.chunk_infos]
    finally:
        reader.close()


@pytest.mark.parametrize("compression", ["bz2", "lz4"])
def test_a_ros1_bag_cut_short_keeps_every_intact_chunk(
    compression: str, tmp_path: Path, tiny_model: Path
) -> None:
    full = hostile.ros1_bag(tmp_path / "full.bag", 12, compression=compression, chunk_threshold=8000)
    chunks = _chunks(full)
    assert len(chunks) >= 6
    cut_at = chunks[5][0] + 40  # inside the sixth chunk's record: five chunks are whole
    cut = tmp_path / "cut.bag"
    cut.write_bytes(full.read_bytes()[:cut_at])
    out = tmp_path / "out.mcap"
    result, s = graspbag_run(cut, out, tiny_model)
    assert result.exit_code == 3, result.output
    expected = sum(n for _, n in chunks[:5])
    assert s["frames_in"] == s["frames_ok"] == expected, s
    assert "records were walked" in result.output and "truncated" in (s["stopped"] or ""), result.output
    [report] = viewer(out)
    assert report["undecodable"] == 0 and report["unpaired"] == 0


def test_a_broken_chunk_of_a_walked_bag_is_skipped(tmp_path: Path, tiny_model: Path) -> None:
    """No index (cut short) and the second chunk's first record header broken: that chunk is one
    loss, every other intact chunk is read."""
    full = hostile.ros1_bag(tmp_path / "full.bag", 12, compression="bz2", chunk_threshold=8000)
    chunks = _chunks(full)
    data = bytearray(full.read_bytes()[: chunks[-1][0]])  # the last chunk and the index cut off
    # An uncompressed copy is not needed: a bz2 chunk whose bytes are overwritten does not inflate.
    second = chunks[1][0]
    (hlen,) = struct.unpack_from("<I", data, second)
    data_at = second + 8 + hlen
    data[data_at + 10 : data_at + 30] = b"\x00" * 20
    bad = tmp_path / "bad.bag"
    bad.write_bytes(bytes(data))
    out = tmp_path / "out.mcap"
    result, s = graspbag_run(bad, out, tiny_model)
    assert result.exit_code == 3, result.output
    assert s["frames_ok"] == sum(n for _, n in chunks[:-1]) - chunks[1][1], s
    reasons = [d["reason"] for d in s["damage"]]
    assert any("damaged chunk" in r for r in reasons), reasons


def test_a_ros2_bag_with_truncated_mcap_storage_is_salvaged_as_the_file_is(
    tmp_path: Path, tiny_model: Path
) -> None:
    bag = tmp_path / "bag"
    shutil.copytree(FIXTURES / "ros2_mcap", bag)
    storage = bag / "ros2_mcap.mcap"
    storage.write_bytes(storage.read_bytes()[: storage.stat().st_size * 2 // 3])
    result, s = graspbag_run(bag, tmp_path / "bag.out.mcap", tiny_model)
    assert result.exit_code == 3, result.output
    direct, d = graspbag_run(storage, tmp_path / "file.out.mcap", tiny_model)
    assert direct.exit_code == 3
    assert s["frames_ok"] == d["frames_ok"] > 0 and s["damage"] == d["damage"]
    [report] = viewer(tmp_path / "bag.out.mcap")
    assert report["undecodable"] == 0 and report["unpaired"] == 0
