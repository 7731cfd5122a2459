"""The report says what the record says (issue 29, "the record is the truth"): a station writes a board's report
first and records the run second, so a process killed between the two leaves a PASS report behind a run the
database never got; the next start at that fixture closes the run as ABORTED, and the report must then say
ABORTED too, not the verdict it was written with.

The kill lands exactly between the two writes: the kill harness (bench/common/progress.py) stops the process at
its "record" progress event, which the station raises after the report is on disk and before the database
write. The database is read with sqlite3 directly.
"""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
from pathlib import Path


def _calibrate(here: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", "bench", "calibrate", "--port", "mock://?profile=typical&seed=4", "--stage",
            "mock", "--steps", "20", "--db", f"sqlite:///{here / 'r.sqlite'}", "--out", str(here / "reports"),
            "--json", "--station-id", "line-29"]
    return subprocess.run(argv, capture_output=True, text=True, timeout=120, env={**os.environ, **env})


def test_a_report_left_by_a_run_killed_before_its_record_is_marked_aborted_by_the_next_start(tmp_path) -> None:
    written_with = "PASS"  # a typical board on the simulated stage passes (its screen line says so, below)
    here = tmp_path / "kill"
    here.mkdir()
    killed = _calibrate(here, {"COMPASS_KILL_AT_EVENT": "note:record", "COMPASS_KILL_SIGNAL": "KILL"})
    assert killed.returncode == -9, (killed.returncode, killed.stderr[-1500:])
    (report_json,) = (here / "reports").glob("*-*.json")
    left = json.loads(report_json.read_text())
    assert left["verdict"] == written_with  # the report reached the disk, the record did not
    html_path = report_json.with_suffix(".html")
    assert f'<span class="{written_with}">{written_with}</span>' in html_path.read_text()

    after = _calibrate(here, {})
    assert f"run {left['run_uuid'][:8]}" in after.stderr and "recorded as ABORTED now" in after.stderr, \
        after.stderr[-1500:]
    conn = sqlite3.connect(f"file:{here / 'r.sqlite'}?mode=ro", uri=True)
    try:
        (verdict,) = conn.execute("SELECT verdict FROM runs WHERE run_uuid = ?", (left["run_uuid"],)).fetchone()
    finally:
        conn.close()
    assert verdict == "ABORTED"
    marked = json.loads(report_json.read_text())
    assert marked["verdict"] == verdict and marked["verdict_when_written"] == written_with
    assert "recorded it as ABORTED" in marked["error"]
    page = html_path.read_text()
    heading = page[page.index("<h1>"):page.index("</h1>")]
    assert "ABORTED" in heading and written_with not in heading, heading
    assert "Measurements" in page  # what the run saw stays
    # the next board's own report is untouched: one run, one verdict
    others = [json.loads(p.read_text()) for p in (here / "reports").glob("*-*.json") if p != report_json]
    assert [o["verdict"] for o in others] == [written_with] == [json.loads(after.stdout.splitlines()[-1])["verdict"]]
