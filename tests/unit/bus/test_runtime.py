"""bus.runtime helpers that need no session."""

from __future__ import annotations

import pytest

from bus.runtime import write_json_atomic


def test_an_atomic_write_that_fails_reports_its_own_error(tmp_path):
    """Where the file cannot be written, the error is the write's, not the clean-up's."""
    (tmp_path / "a-file").write_text("")
    with pytest.raises(NotADirectoryError) as failed:
        write_json_atomic(tmp_path / "a-file" / "front.json", {"window": 2})
    assert failed.value.filename.endswith("front.json.tmp")
    assert failed.value.__context__ is None, "no second error while cleaning up"


def test_an_atomic_write_leaves_the_whole_file_only(tmp_path):
    write_json_atomic(tmp_path / "front.json", {"window": 2})
    assert [p.name for p in tmp_path.iterdir()] == ["front.json"]
    assert (tmp_path / "front.json").read_text() == '{\n "window": 2\n}\n'
