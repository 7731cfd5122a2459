"""The station page in a real browser: four simulated fixtures driven to PASS, FAIL, ERROR and
ABORTED from the page, the verdicts against the database, two browsers, the history's charts."""

from __future__ import annotations

import json
import urllib.request

from bench.station.limits import load_limits

from .station_setup import serve_station

VERDICT_WAIT_MS = 60_000  # a generous ceiling, never a timing assertion: a simulated run takes a second


def _card(page, name: str):
    return page.locator(f"section.card[data-fixture='{name}']")


def _start(page, name: str, serial: str) -> None:
    card = _card(page, name)
    card.locator("input.serial").fill(serial)
    card.locator("input.serial").press("Enter")  # as a barcode scanner ends its serial


def _verdict(page, name: str) -> str:
    card = _card(page, name)
    card.locator(".verdict:not([hidden])").wait_for(timeout=VERDICT_WAIT_MS)
    return card.locator(".verdict").inner_text().strip()


def test_a_station_of_four_fixtures_runs_from_the_browser(browser, console, tmp_path) -> None:
    with serve_station(tmp_path) as station:
        page = browser.new_page()
        console.watch(page)
        page.goto(station.url)
        page.locator("#conn.up").wait_for()
        page.fill("#operator", "ana")
        page.locator("#operator").dispatch_event("change")
        watcher = browser.new_page()  # a second browser on the same station: it watches
        console.watch(watcher)
        watcher.goto(station.url)
        watcher.locator("#conn.up").wait_for()

        for name, serial in (("1", "CB-0001"), ("2", "CB-0002"), ("3", "CB-0003")):
            _start(page, name, serial)
        _start(page, "4", "CB-0004")
        prompt = _card(page, "4").locator(".prompt:not([hidden])")
        prompt.wait_for(timeout=VERDICT_WAIT_MS)
        assert "turn the fixture to" in prompt.inner_text()
        # the watcher sees who controls fixture 4 and cannot press its buttons
        assert "controlled by ana" in _card(watcher, "4").locator(".who").inner_text()
        assert _card(watcher, "4").locator("button.abort").is_disabled()
        assert _card(watcher, "4").locator("button.turned").is_disabled()
        _card(page, "4").locator("button.abort").click()

        shown = {name: _verdict(page, name) for name in "1234"}
        assert shown == {"1": "PASS", "2": "FAIL", "3": "ERROR", "4": "ABORTED"}, shown
        assert {name: _verdict(watcher, name) for name in "1234"} == shown

        runs = {r["fixture"]: r for r in station.store.runs()}
        assert {name: r["verdict"] for name, r in runs.items()} == shown  # the page says what the database holds
        for name in "1234":
            card = _card(page, name)
            assert card.locator("b.board").inner_text() == f"CB-000{name}" == runs[name]["board_serial"]
            assert f"run {runs[name]['id']}" in card.locator(".facts").inner_text()
            assert runs[name]["operator"] == "ana"
        # the failed limits in words: the dead flip coil's two flip effects, below the data-sheet limit
        low = load_limits().get("flip_effect_x_a_per_m").low
        assert set(runs["2"]["failed_limits"]) == {"flip_effect_x_a_per_m", "flip_effect_y_a_per_m"}
        why = _card(page, "2").locator(".why").inner_text()
        assert "x flip effect" in why and "y flip effect" in why and f"below its lower limit {low:g} A/m" in why
        assert runs["3"]["failed_step"] == "capture" and "read failed" in _card(page, "3").locator(".why").inner_text()
        assert runs["4"]["error"].endswith("stopped by the operator")
        assert "next one and scan its serial" in _card(page, "1").locator(".next").inner_text()
        # the PASS board's Lissajous: the 36 raw readings of the capture and the corrected circle
        assert _card(page, "1").locator("svg circle.raw").count() == 36
        assert _card(page, "1").locator("svg ellipse.ideal").count() == 1

        # the watcher's own start is refused while ana controls fixture 1
        assert _card(watcher, "1").locator("input.serial").is_disabled()
        state = json.loads(urllib.request.urlopen(station.url + "api/state").read())
        assert state["fixtures"][0]["operator"] == "ana"

        # history: yield of the judged runs (PASS of PASS + FAIL), the Pareto, a chart per measurement
        page.locator("#charts .mchart").first.wait_for()
        assert page.locator(".tile[data-tile='yield'] b").inner_text() == "50.0 %"
        assert "1 of 2 judged" in page.locator(".tile[data-tile='yield']").inner_text()
        pareto = page.locator("#pareto").inner_text()
        assert "x flip effect" in pareto and "y flip effect" in pareto
        judged = [r for r in runs.values() if r["verdict"] in ("PASS", "MARGINAL", "FAIL")]
        chart = page.locator(".mchart[data-measurement='flip_effect_x_a_per_m']")
        assert chart.locator("svg").count() == 2  # histogram and control chart
        assert chart.locator("line.limit").count() == 2  # the LSL on each
        assert chart.locator("svg circle.pt").count() == len(judged)
        assert chart.locator("svg circle.pt.out").count() == 1  # the dead coil's run, beyond the LSL
        # Cpk by its textbook definition, (mean - LSL) / 3 s over the judged runs, with the n it came from
        values = [r["measurements"]["flip_effect_x_a_per_m"]["value"] for r in judged]
        mean = sum(values) / len(values)
        s = (sum((v - mean) ** 2 for v in values) / (len(values) - 1)) ** 0.5
        assert chart.locator(".cpk").inner_text() == f"Cpk {(mean - low) / (3 * s):.2f} (n = {len(values)})"
        assert "too few runs" in page.locator("#charts").inner_text()
        assert page.locator("#recent tbody tr").count() == 4
        page.close()
        watcher.close()
    assert console.errors == []


def test_the_next_board_at_a_fixture_and_a_wrong_label(browser, console, tmp_path) -> None:
    """A board whose label disagrees with what it reports is not run; the next board runs with its own number."""
    from bench.cli.station_cmds import Fixture
    fixtures = (Fixture("1", "mock://?profile=typical&seed={n}", "mock"),)
    with serve_station(tmp_path, fixtures) as station:
        page = browser.new_page()
        console.watch(page)
        page.goto(station.url)
        page.locator("#conn.up").wait_for()
        _start(page, "1", "NOT-THIS-ONE")
        refused = _card(page, "1").locator(".refused:not([hidden])")
        refused.wait_for(timeout=VERDICT_WAIT_MS)
        assert "SIM-00000001" in refused.inner_text() and "nothing was run" in refused.inner_text()
        assert station.store.runs() == []
        _start(page, "1", "SIM-00000002")  # the second board at the fixture: seed {n} = 2
        assert _verdict(page, "1") in ("PASS", "MARGINAL")
        assert [r["board_serial"] for r in station.store.runs()] == ["SIM-00000002"]
        report = _card(page, "1").locator(".facts a")
        with page.context.expect_page() as opened:
            report.click()
        assert "SIM-00000002" in opened.value.content()
        opened.value.close()
        page.close()
    assert console.errors == []
