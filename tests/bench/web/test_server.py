"""The pages' server without a browser: the bind and token policy, the token checked on every
request, requests from other sites refused, one operator per fixture, the command's bad input."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request

import pytest

from bench.cli import main
from bench.station.results import ResultsStore
from bench.web.server import parse_bind, token_for

from .station_setup import serve_station


def _get(url: str, headers: dict | None = None) -> tuple[int, str, dict]:
    class NoRedirect(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *args, **kwargs):
            return None
    opener = urllib.request.build_opener(NoRedirect)
    try:
        with opener.open(urllib.request.Request(url, headers=headers or {}), timeout=10) as r:
            return r.status, r.read().decode(), dict(r.headers)
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode(), dict(exc.headers)


def _post(url: str, body: object, headers: dict | None = None) -> tuple[int, str]:
    data = json.dumps(body).encode()
    request = urllib.request.Request(url, data, {"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(request, timeout=10) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()


def test_bind_policy() -> None:
    assert token_for(parse_bind("127.0.0.1:8080"), None) == (None, False)  # loopback: no token needed
    assert token_for(parse_bind("[::1]:8080"), None) == (None, False)
    token, generated = token_for(parse_bind("0.0.0.0:8080"), None)  # anywhere else: always one
    assert generated and token is not None and len(token) >= 20
    assert token_for(parse_bind("0.0.0.0:8080"), None)[0] != token  # generated afresh, not a constant
    assert token_for(parse_bind("192.168.1.5:80"), "s3cret-line-1") == ("s3cret-line-1", False)
    for bad in ("8080", "host:80", "127.0.0.1:99999", "127.0.0.1:"):
        with pytest.raises(ValueError, match="--bind"):
            parse_bind(bad)
    with pytest.raises(ValueError, match="--token"):
        token_for(parse_bind("0.0.0.0:1"), "short")


def test_every_request_carries_the_token(tmp_path) -> None:
    token = "line-1-token-0123"
    with serve_station(tmp_path, token=token) as station:
        base = station.url
        for path in ("", "events", "api/state", "static/station.js", "reports/x.html", "nowhere"):
            code, body, _ = _get(base + path)
            assert code == 401 and "token" in body, path
            assert _get(base + path, {"Authorization": "Bearer wrong-token-000"})[0] == 401
        assert _post(base + "api/fixtures/1/claim", {"client": "c"})[0] == 401
        assert _get(base + "api/state", {"Authorization": f"Bearer {token}"})[0] == 200
        assert _get(base + f"api/state?token={token}")[0] == 200
        code, _, headers = _get(base + f"?token={token}")  # the printed address: the token becomes a cookie
        assert code == 303 and headers["location"] == "/"
        cookie = headers["set-cookie"].split(";")[0]
        assert "httponly" in headers["set-cookie"].lower() and "samesite=strict" in headers["set-cookie"].lower()
        code, body, _ = _get(base, {"Cookie": cookie})
        assert code == 200 and "<title>Station line-1" in body
        assert _get(base + "static/charts.js", {"Cookie": cookie})[0] == 200
        assert _get(base, {"Cookie": "compass_bench_token=" + token[:-1] + "X"})[0] == 401


def test_buttons_refused_from_other_sites_and_to_other_operators(tmp_path) -> None:
    with serve_station(tmp_path) as station:
        fixture = station.url + "api/fixtures/1/"
        assert _post(fixture + "claim", {"client": "a", "operator": "ana"},
                     {"Origin": "http://evil.example"})[0] == 403
        request = urllib.request.Request(fixture + "claim", b"client=a", {"Content-Type": "text/plain"})
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(request, timeout=10)
        assert refused.value.code == 415
        assert _post(fixture + "claim", {"client": "a", "operator": "ana"}) == (200, '{"ok":true}')
        code, text = _post(fixture + "claim", {"client": "b", "operator": "bo"})
        assert code == 409 and "controlled by ana" in text
        assert _post(fixture + "start", {"client": "b", "serial": "X1"})[0] == 409
        assert _post(fixture + "abort", {"client": "b"})[0] == 409
        assert _post(fixture + "release", {"client": "b"})[0] == 409
        assert _post(fixture + "release", {"client": "a"})[0] == 200
        assert _post(fixture + "claim", {"client": "b", "operator": "bo"})[0] == 200  # free again: bo takes it
        assert _post(station.url + "api/fixtures/9/claim", {"client": "b"})[0] == 404
        assert _post(fixture + "explode", {"client": "b"})[0] == 404
        assert _post(fixture + "start", {"client": "b", "serial": "x" * 65})[0] == 409
        assert station.store.runs() == []  # nothing refused reached a board


@pytest.mark.parametrize("argv, message", [
    (["station", "serve", "--bind", "nowhere"], "--bind 'nowhere': expected HOST:PORT"),
    (["station", "serve", "--fixture", "mock://=mock", "--bind", "0.0.0.0:1", "--token", "abc"], "--token: at least 8"),
    (["station", "serve", "--bind", "127.0.0.1:0"], "needs a board"),
    (["station", "serve", "--station", "/nonexistent/station.toml"], "no such file"),
    # a stage no fixture could open: refused before the page is served, as calibrate does, with the closest name
    (["station", "serve", "--fixture", "mock://=mock", "--fixture", "mock://?seed=2=mokc", "--bind", "127.0.0.1:0"],
     "fixture 2: --stage 'mokc': expected mock, manual or grbl:PORT (did you mean mock?)"),
    (["capture", "--port", "mock://", "--stage", "mock", "--csv", "x.csv", "--live", "--bind", "example.com:80"],
     "is not an IP address"),
])
def test_bad_input_is_one_line(argv, message, capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_station_serve_elsewhere_prints_a_generated_token_and_checks_it(tmp_path) -> None:
    """And Ctrl-C while a board runs: the run is recorded ABORTED before the server goes."""
    db = f"sqlite:///{tmp_path / 'r.sqlite'}"
    proc = subprocess.Popen([sys.executable, "-m", "bench", "station", "serve", "--fixture",
                             "mock://?serial_number={serial}=manual", "--fixture", "mock://?seed=2=grbl:/dev/compass-no-turntable-here",
                             "--bind", "0.0.0.0:0", "--db", db, "--out", str(tmp_path / "reports")],
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        assert line.startswith("station page (2 fixtures): http://"), line
        url = line.split(": ", 1)[1].strip()
        base, _, token = url.partition("?token=")
        assert len(token) >= 20
        assert _get(base + "api/state")[0] == 401
        bearer = {"Authorization": f"Bearer {token}"}
        code, body, _ = _get(base + "api/state", bearer)
        assert code == 200 and json.loads(body)["fixtures"][0]["port"] == "mock://?..."  # its query not shown
        # a stage whose port is not there: that fixture's card says so, no run is recorded
        assert _post(base + "api/fixtures/2/start", {"client": "c", "serial": ""}, bearer)[0] == 200
        for _ in range(1200):
            second = json.loads(_get(base + "api/state", bearer)[1])["fixtures"][1]
            if second["state"] != "running":
                break
            time.sleep(0.05)
        assert second["state"] == "refused" and "cannot open the turntable controller's port" in second["message"] \
            and "/dev/compass-no-turntable-here" in second["message"], second
        assert _post(base + "api/fixtures/1/start", {"client": "c", "serial": "CB-9"}, bearer)[0] == 200
        for _ in range(1200):  # the manual stage asks for the first turn: the run is under way
            if json.loads(_get(base + "api/state", bearer)[1])["fixtures"][0]["prompt"]:
                break
            time.sleep(0.05)
        else:
            raise AssertionError("the run never asked for a turn")
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    runs = ResultsStore(db).runs()
    assert [(r["board_serial"], r["verdict"]) for r in runs] == [("CB-9", "ABORTED")]


def test_the_lissajous_fills_in_reading_by_reading(tmp_path) -> None:
    """A manual fixture turned as the page asks (the operator sets the simulator process's heading, then presses
    Turned): at the k-th turn of the capture the page holds k readings, and the board passes."""
    from bench.cli.station_cmds import Fixture
    from tests.bench.cli.test_cli import _control, mock_process
    with mock_process("--tcp", "127.0.0.1:0", "mock://?profile=typical&seed=4") as (port, control), \
            serve_station(tmp_path, (Fixture("1", port, "manual"),)) as station:
        control = control.split(" ", 1)[1]
        fixture = station.url + "api/fixtures/1/"
        assert _post(fixture + "start", {"client": "c", "serial": "SIM-00000004", "operator": "ana"})[0] == 200
        seen: list[tuple[str, int]] = []
        for _ in range(20_000):
            fx = json.loads(_get(station.url + "api/state")[1])["fixtures"][0]
            if fx["state"] != "running":
                break
            if fx["prompt"]:
                seen.append((fx["step"], len(fx["raw"])))
                angle = float(fx["prompt"].split("turn the fixture to ")[1].split(" deg")[0])
                assert _control(control, f"set heading_deg {angle}") == "ok"
                assert _post(fixture + "turned", {"client": "c"})[0] == 200
                for _ in range(2000):  # until the page has taken the turn
                    if json.loads(_get(station.url + "api/state")[1])["fixtures"][0]["prompt"] != fx["prompt"]:
                        break
                    time.sleep(0.01)
            time.sleep(0.01)
        assert [n for step, n in seen if step == "capture"] == list(range(36)), seen
        runs = station.store.runs()
        assert fx["verdict"] in ("PASS", "MARGINAL"), (fx["failed"], fx["error"])
        assert [(r["verdict"], r["board_serial"]) for r in runs] == [(fx["verdict"], "SIM-00000004")]
        assert len(fx["raw"]) == 36
