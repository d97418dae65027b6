"""tests/golden.py picks the record of its own host, else the one of unknown origin, else none."""

import json

import pytest

from tests import golden


@pytest.fixture
def records(tmp_path, monkeypatch):
    path = tmp_path / "golden.json"
    path.write_text(json.dumps({"records": [
        {"host": None, "recorded_at_commit": "a", "runs": {"old": [{"x": 1.0}], "both": [{"x": 2.0}]}},
        {"host": "h1", "recorded_at_commit": "b", "runs": {"both": [{"x": 3.0}]}}]}))
    monkeypatch.setattr(golden, "GOLDEN_PATH", str(path))
    return monkeypatch


def test_a_host_reads_its_own_record_then_the_unknown_hosts(records):
    records.setattr(golden, "host_fingerprint", lambda: "h1")
    assert golden.load("both") == [{"x": 3.0}] and golden.load("old") == [{"x": 1.0}]
    records.setattr(golden, "host_fingerprint", lambda: "h2")
    assert golden.load("both") == [{"x": 2.0}] and golden.load("new") is None
    with pytest.warns(UserWarning, match="no golden record of new for this host"):
        golden.assert_matches("new", [{"x": 5.0}])
    with pytest.raises(AssertionError):
        golden.assert_matches("both", [{"x": 2.1}])


def test_writing_drops_the_rerecorded_runs_of_other_hosts(records):
    records.setattr(golden, "host_fingerprint", lambda: "h1")
    written = golden.write({"both": [{"x": 4.0}]}, "c", keep_other_hosts=False)
    assert written == [{"host": None, "recorded_at_commit": "a", "runs": {"old": [{"x": 1.0}]}},
                       {"host": "h1", "recorded_at_commit": "c", "runs": {"both": [{"x": 4.0}]}}]
    kept = golden.write({"both": [{"x": 4.0}]}, "c", keep_other_hosts=True)
    assert kept[0]["runs"] == {"old": [{"x": 1.0}], "both": [{"x": 2.0}]}


def test_the_fingerprint_is_stable_and_short():
    assert golden.host_fingerprint() == golden.host_fingerprint()
    assert len(golden.host_fingerprint()) == 12
