"""A database password never leaves the command line it was given on (issue 18): not in a message,
a report, a JSON line, an exported CSV or a stored record, in whatever form the URL carries it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.cli import main
from bench.station.results import redact_url

SECRET = "s3cr3t-Pa55"


@pytest.mark.parametrize("url, shown", [
    (f"postgresql://u:{SECRET}@127.0.0.1:5432/db", "postgresql://u:***@127.0.0.1:5432/db"),
    (f"postgresql://u@127.0.0.1:5432/db?password={SECRET}", "postgresql://u@127.0.0.1:5432/db?password=***"),
    (f"postgresql://u@h/db?sslmode=require&PASSWORD={SECRET}", "postgresql://u@h/db?sslmode=require&PASSWORD=***"),
    (f"postgresql://u:{SECRET}@[127.0.0.1/db", "postgresql://(a malformed URL, not shown)"),
    (f"postgresql://u:{SECRET}@127.0.0.1:notaport/db", "postgresql://(a malformed URL, not shown)"),
    (f"host=127.0.0.1 password={SECRET} dbname=x", "host=127.0.0.1 password=*** dbname=x"),
    (f"host=127.0.0.1 password='{SECRET} x' dbname=x", "host=127.0.0.1 password=*** dbname=x"),
    ("sqlite:///results.sqlite", "sqlite:///results.sqlite"),
])
def test_redact_url_hides_every_form_of_password(url: str, shown: str) -> None:
    assert redact_url(url) == shown


def _secret_urls(base: str) -> list[str]:
    """The same database with the password in each place a URL can carry one."""
    scheme, _, rest = base.partition("://")
    userinfo, _, hostpart = rest.rpartition("@")
    return [f"{scheme}://{userinfo}:{SECRET}@{hostpart}", f"{base}?password={SECRET}"]


def _everything_written(folder: Path) -> str:
    return "\n".join(p.read_bytes().decode("utf-8", "replace") for p in sorted(folder.rglob("*")) if p.is_file())


@pytest.mark.parametrize("url", [
    f"postgresql://nobody:{SECRET}@127.0.0.1:1/x",
    f"postgresql://nobody@127.0.0.1:1/x?password={SECRET}",
    f"postgresql://nobody:{SECRET}@[127.0.0.1/x",
    f"postgresql://nobody@127.0.0.1:1/x?password={SECRET}&bogus_option=1",
    f"password={SECRET} host=127.0.0.1",
])
@pytest.mark.parametrize("command", ["results", "calibrate", "station"])
def test_no_message_shows_the_password(url: str, command: str, tmp_path, capsys) -> None:
    if command == "results":
        argv = ["results", "--db", url, "--json"]
    elif command == "calibrate":
        argv = ["calibrate", "--port", "mock://", "--stage", "mock", "--db", url, "--out", str(tmp_path / "r")]
    else:
        station = tmp_path / "station.toml"
        station.write_text(f"db = {json.dumps(url)}\n[[fixture]]\nport = \"mock://\"\nstage = \"mock\"\n")
        argv = ["calibrate", "--station", str(station), "--out", str(tmp_path / "r")]
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 2 and err.startswith("compass-bench: error: --db "), err
    assert SECRET not in out + err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("db_url", ["postgresql"], indirect=True)  # a SQLite URL carries no password
@pytest.mark.parametrize("boards", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_nothing_a_station_writes_holds_the_password(db_url, tmp_path, capsys, boards: int) -> None:
    """A board a calibrate in the default run, two (the multi-board station's messages too) in the slow tier."""
    for i, url in enumerate(_secret_urls(db_url)):  # the test server trusts: the password is carried, not checked
        reports = tmp_path / f"reports{i}"
        # simulated time: the board's conversions and the mock stage's turns pass at once (the same board)
        code = main(["calibrate", "--port", "mock://?profile=typical&simulated_time=true", "--stage", "mock", "--db",
                     url, "--out", str(reports), "--boards", str(boards), "--json"])
        out, err = capsys.readouterr()
        assert code == 0, err
        code = main(["results", "--db", url, "--json", "--csv", str(tmp_path / f"runs{i}.csv"), "--report",
                     str(tmp_path / f"summary{i}.html")])
        out2, err2 = capsys.readouterr()
        assert code == 0, err2
        assert SECRET not in out + err + out2 + err2
        assert len(json.loads(out2)["runs"]) == boards * (i + 1)
    written = _everything_written(tmp_path)
    assert "<html>" in written and SECRET not in written
    import psycopg
    with psycopg.connect(db_url) as conn:  # every stored text column of every table
        tables = [r[0] for r in conn.execute(
            "SELECT table_name FROM information_schema.tables WHERE table_schema = 'public'")]
        for table in tables:
            for row in conn.execute(f'SELECT * FROM "{table}"'):
                assert SECRET not in repr(row), table


@pytest.mark.parametrize("url, secret", [
    ("postgresql://u:secret%zz@127.0.0.1:1/x", "secret%zz"),  # the driver's message quotes the bad escape
    ("postgresql://u@127.0.0.1:1/x?options=-c%20password%3Dsecret5", "secret5"),  # libpq's options set a password
    ("postgresql://u@127.0.0.1:1/x?pass%77ord=hunter22", "hunter22"),  # a key named like a secret, percent-encoded
    ("postgresql://u@127.0.0.1:1/x?api_token=tok-123456", "tok-123456"),
])
def test_every_url_part_that_can_carry_a_secret_is_masked_in_what_a_library_says(url, secret, capsys) -> None:
    code = main(["results", "--db", url])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("compass-bench: error: --db "), err
    assert secret not in err and secret[:6] not in err and "***" in err, err
    from bench.station.results import redact_text
    quoted = f'invalid token: "{secret}"; connection to {url} failed; -c password={secret}'
    assert secret not in redact_text(quoted, url)
