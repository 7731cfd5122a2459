"""What an operator met and did not expect (issue 32): `results --limit N` gave the oldest runs,
`results --report` said nothing while it drew, and progress lines counted "0/1 stage"."""

from __future__ import annotations

import json
import re

from bench.station.limits import Judgement
from bench.station.outcome import Verdict
from bench.station.results import MeasurementRow, ResultsStore, RunRecord
from tests.conftest import run_cli


def _store_with_runs(path, serials) -> str:
    """A results database holding one run per serial, recorded in this order (the truth of 'latest')."""
    url = f"sqlite:///{path}"
    store = ResultsStore(url)
    for k, serial in enumerate(serials):
        store.record(RunRecord(serial, "1.0", "0.1", "line-1", "ana", "1", "mock://", f"2026-01-0{k + 1}T10:00:00Z",
                               f"2026-01-0{k + 1}T10:01:00Z", "test-1", Verdict.PASS,
                               [MeasurementRow("hard_iron_pct", 1.0 + k, "%", None, 5.0, Judgement.PASS)]))
    store.close()
    return url


def test_results_limit_gives_the_latest_runs_newest_first(tmp_path, capsys) -> None:
    url = _store_with_runs(tmp_path / "r.sqlite", ["SN-1", "SN-2", "SN-3", "SN-4", "SN-5"])
    code, out, err = run_cli(capsys, "results", "--db", url, "--limit", "2", "--json")
    assert code == 0, err
    assert [r["board_serial"] for r in json.loads(out)["runs"]] == ["SN-5", "SN-4"]
    code, out, err = run_cli(capsys, "results", "--db", url, "--limit", "1")
    assert code == 0, err
    header, first = out.splitlines()[0], out.splitlines()[1]
    assert "latest" in header and "newest first" in header
    assert "SN-5" in first and "SN-1" not in out
    code, out, err = run_cli(capsys, "results", "--db", url)
    assert code == 0, err
    assert "oldest first" in out.splitlines()[0]
    listed = [line.split()[1] for line in out.splitlines()[1:6]]
    assert listed == ["SN-1", "SN-2", "SN-3", "SN-4", "SN-5"]


def test_results_report_shows_its_progress(tmp_path, capsys) -> None:
    url = _store_with_runs(tmp_path / "r.sqlite", ["SN-1", "SN-2", "SN-3"])
    report = tmp_path / "summary.html"
    code, out, err = run_cli(capsys, "results", "--db", url, "--report", str(report))
    assert code == 0, err
    assert report.exists()
    # one measurement in the runs: one chart drawn, said before and when done
    assert "report: charts: 0/1 hard_iron_pct" in err and "report: charts: 1/1" in err


def test_progress_counts_real_units(tmp_path, capsys) -> None:
    code, out, err = run_cli(capsys, "calibrate", "--port", "mock://?profile=typical&seed=2", "--stage", "mock",
                             "--db", f"sqlite:///{tmp_path / 'r.sqlite'}", "--out", str(tmp_path / "rep"))
    assert code == 0, err
    progress = [line for line in err.splitlines() if line.startswith("calibrate: ")]
    counts = [tuple(map(int, m.groups())) for line in progress if (m := re.match(r"calibrate: (\d+)/(\d+) ", line))]
    assert counts, progress
    assert all(total > 1 for _, total in counts), [line for line in progress if " 0/1 " in line or " 1/1 " in line]
    # the capture counts its 36 turntable steps (the station's default), the verification its 8 angles
    assert (36, 36) in counts and (8, 8) in counts
    for step in ("identify", "stage", "self-test", "offset", "fit", "write", "judge"):
        assert any(line.startswith(f"calibrate: {step} (step ") for line in progress), (step, progress)
