"""The committed expert-success records (``fixtures/libero/expert_success*.json``) and their
Markdown tables: each table is what ``write_markdown`` makes of its JSON, and each count in the
JSON adds up from its episodes (the tables quoted in docs/RESULTS.md cannot drift from the runs)."""
import json
from pathlib import Path

import pytest

from wasd_sim.expert_episodes import write_markdown

RECORDS = sorted((Path(__file__).resolve().parents[3] / "fixtures" / "libero").glob("expert_success*.json"))


def test_records_exist():
    assert len(RECORDS) >= 4, RECORDS


@pytest.mark.parametrize("record", RECORDS, ids=lambda p: p.name)
def test_table_is_made_from_its_record(record, tmp_path):
    out = tmp_path / "table.md"
    write_markdown(json.loads(record.read_text()), str(out))
    assert out.read_text() == record.with_suffix(".md").read_text()


@pytest.mark.parametrize("record", RECORDS, ids=lambda p: p.name)
def test_counts_add_up(record):
    for suite, s in json.loads(record.read_text())["suites"].items():
        episodes = [e for t in s["tasks"] for e in t["episodes"]]
        assert s["episodes"] == len(episodes), suite
        assert s["successes"] == sum(e["success"] for e in episodes), suite
        for t in s["tasks"]:
            assert t["successes"] == sum(e["success"] for e in t["episodes"]), (suite, t["task_id"])
            if suite in ("libero_goal", "libero_10"):  # recorded on the demonstration init states only
                assert all(0 <= e["episode"] <= 19 for e in t["episodes"]), (suite, t["task_id"])
