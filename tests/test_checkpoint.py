"""Checkpoints of the studies: a corrupt or partial part file is detected, reported and recomputed."""

import json

import pytest

from powerbalance.io import CheckpointWarning, read_checkpoint, write_checkpoint


def test_round_trip_and_other_configuration(tmp_path):
    p = tmp_path / "parts" / "a.json"
    write_checkpoint(p, "cfg-1", {"x": [1.0, float("nan")], "n": 3})
    assert read_checkpoint(p, "cfg-1") == {"x": [1.0, None], "n": 3}
    assert read_checkpoint(p, "cfg-2") is None
    assert read_checkpoint(tmp_path / "missing.json", "cfg-1") is None


@pytest.mark.parametrize("damage", [
    lambda t: t[: len(t) // 2],                                  # truncated (cp interrupted, disk full)
    lambda t: t[:-1],                                            # one character short
    lambda t: "",                                                # empty file
    lambda t: "\x00\x01garbage",                                 # not JSON
    lambda t: json.dumps({"cfg": "cfg-1", "part": 1}),           # a foreign JSON file
    lambda t: t.replace('"part"', '"prat"'),                     # wrong fields (same length)
])
def test_corrupt_file_is_reported_moved_aside_and_recomputed(tmp_path, damage):
    p = tmp_path / "a.json"
    write_checkpoint(p, "cfg-1", {"x": list(range(50))})
    p.write_text(damage(p.read_text()))
    with pytest.warns(CheckpointWarning, match=r"a\.json: unreadable"):
        assert read_checkpoint(p, "cfg-1") is None
    assert not p.exists() and (tmp_path / "a.json.corrupt").exists()
    write_checkpoint(p, "cfg-1", {"x": [0]})                     # the recomputed part replaces it
    assert read_checkpoint(p, "cfg-1") == {"x": [0]}


def test_binary_garbage(tmp_path):
    p = tmp_path / "b.json"
    p.write_bytes(b"\xff\xfe\x00 not text")
    with pytest.warns(CheckpointWarning):
        assert read_checkpoint(p, "k") is None


def test_files_from_before_the_header_are_still_read(tmp_path):
    p = tmp_path / "old.json"
    p.write_text(json.dumps({"config": "k", "part": {"a": 1}}))
    assert read_checkpoint(p, "k") == {"a": 1}
    p.write_text(json.dumps({"config": "k", "rows": {"r": [1]}}))
    assert read_checkpoint(p, "k") == {"r": [1]}
    p.write_text(json.dumps({"config": "k", "rows": {"r": [1]}})[:-3])      # truncated old file
    with pytest.warns(CheckpointWarning):
        assert read_checkpoint(p, "k") is None
