"""A finished run whose record cannot be written (the database locked past the wait, or gone) is kept in a
journal beside the database, said so, and written into the database by the next start (issue 29)."""

from __future__ import annotations

import json

from bench.cli import main
from bench.station.results import ResultsBusy, ResultsStore


def test_a_run_the_database_cannot_take_is_journalled_and_written_at_the_next_start(tmp_path, monkeypatch,
                                                                                     capsys) -> None:
    db = tmp_path / "r.sqlite"
    argv = ["calibrate", "--port", "mock://?profile=typical&seed=5", "--stage", "mock", "--db", f"sqlite:///{db}",
            "--out", str(tmp_path / "reports"), "--json"]
    real = ResultsStore.record
    from bench.reports import report
    monkeypatch.setattr(report, "_figures", lambda outcome: [])  # the report's drawings are no part of the record

    def locked(self, run):  # noqa: ANN001 - the store's own signature
        raise ResultsBusy(f"--db {self.url}: the results database is locked by another process (waited 10 s)")
    monkeypatch.setattr(ResultsStore, "record", locked)
    code = main(argv)
    out, err = capsys.readouterr()
    printed = json.loads(out.splitlines()[-1])
    journal = tmp_path / "r.sqlite.pending.jsonl"
    assert journal.is_file() and f"kept in {journal}" in err, err
    kept = [json.loads(line) for line in journal.read_text().splitlines()]
    assert [k["run_uuid"] for k in kept] == [printed["run_uuid"]] and kept[0]["verdict"] == printed["verdict"]
    assert code == {"PASS": 0, "MARGINAL": 0, "FAIL": 1, "ERROR": 7}[printed["verdict"]]
    assert ResultsStore(f"sqlite:///{db}", read_only=True).runs() == []  # not in the database (yet)
    monkeypatch.setattr(ResultsStore, "record", real)
    assert main(argv) in (0, 1)  # the next start
    err = capsys.readouterr().err
    assert "now recorded in it" in err and not journal.exists(), err
    stored = {r["run_uuid"]: r for r in ResultsStore(f"sqlite:///{db}", read_only=True).runs()}
    assert stored[printed["run_uuid"]]["verdict"] == printed["verdict"]
    assert stored[printed["run_uuid"]]["measurement_count"] == len(printed["measurements"])
    assert not ResultsStore(f"sqlite:///{db}", read_only=True).in_progress()  # its in-progress row replaced
