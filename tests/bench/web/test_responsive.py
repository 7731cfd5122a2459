"""The station page on a phone, a tablet and a desktop: at each size, in a real browser, nothing scrolls
sideways, every control lies within the viewport's width, buttons and fields are at least 44 px tall and
wide (WCAG 2.5.5's touch target), and a verdict banner shows its whole word."""

from __future__ import annotations

import os

import pytest

from .station_setup import FIXTURES, serve_station
from .test_station_page import _card, _start, _verdict

# a phone (iPhone 12-15 in CSS pixels), a tablet in portrait (iPad Air), a laptop
VIEWPORTS = ((390, 844), (820, 1180), (1440, 900))
MIN_TARGET_PX = 44
SHOTS = os.environ.get("COMPASS_SHOTS")  # a folder: each size's screenshot, to look at

# what the browser measures, for every control that is displayed: its box, and whether its text is cut off
MEASURE = """() => {
  const shown = (el) => { const r = el.getBoundingClientRect(); return r.width > 0 && r.height > 0 &&
    getComputedStyle(el).visibility !== 'hidden'; };
  const describe = (el) => { const r = el.getBoundingClientRect();
    return {tag: el.tagName.toLowerCase(), cls: el.className, text: (el.innerText || el.placeholder || '').slice(0, 30),
            left: r.left, right: r.right, width: r.width, height: r.height}; };
  const lineCount = (el) => { const range = document.createRange(); range.selectNodeContents(el);
    return new Set([...range.getClientRects()].map((r) => Math.round(r.top))).size; };
  const controls = [...document.querySelectorAll('button, input, select, a')].filter(shown).map(describe);
  const verdicts = [...document.querySelectorAll('.verdict')].filter(shown).map((el) => ({
    text: el.innerText, clipped: el.scrollWidth > el.clientWidth + 1, lines: lineCount(el)}));
  const cards = [...document.querySelectorAll('section.card')].map((el) => el.getBoundingClientRect())
    .map((r) => ({left: r.left, right: r.right, top: r.top}));
  return {viewport: window.innerWidth, scrollWidth: document.documentElement.scrollWidth,
          bodyScrollWidth: document.body.scrollWidth, controls, verdicts, cards};
}"""


@pytest.fixture(scope="module")
def settled_station(browser, tmp_path_factory):
    """One station with a PASS and a FAIL shown (verdicts, the history table and charts filled in)."""
    with serve_station(tmp_path_factory.mktemp("responsive"), FIXTURES[:2]) as station:
        page = browser.new_page()
        page.goto(station.url)
        page.locator("#conn.up").wait_for()
        _start(page, "1", "CB-0001")
        _start(page, "2", "CB-0002")
        assert (_verdict(page, "1"), _verdict(page, "2")) == ("PASS", "FAIL")
        page.locator("#recent tbody tr").nth(1).wait_for()
        yield page
        page.close()


@pytest.mark.parametrize(("width", "height"), VIEWPORTS, ids=[f"{w}x{h}" for w, h in VIEWPORTS])
def test_the_station_page_fits_the_viewport(settled_station, width: int, height: int) -> None:
    page = settled_station
    page.set_viewport_size({"width": width, "height": height})
    page.wait_for_timeout(100)  # one layout after the resize
    m = page.evaluate(MEASURE)
    assert m["viewport"] == width
    assert m["scrollWidth"] <= width and m["bodyScrollWidth"] <= width, \
        f"the page is {max(m['scrollWidth'], m['bodyScrollWidth'])} px wide in a {width} px viewport"
    outside = [c for c in m["controls"] if c["left"] < 0 or c["right"] > width + 0.5]
    assert not outside, f"controls beyond the {width} px viewport: {outside}"
    small = [c for c in m["controls"]
             if c["tag"] != "a" and (c["height"] < MIN_TARGET_PX or c["width"] < MIN_TARGET_PX)]
    assert not small, f"touch targets under {MIN_TARGET_PX} px: {small}"
    links = [c for c in m["controls"] if c["tag"] == "a" and c["height"] < MIN_TARGET_PX]
    assert not links, f"links under {MIN_TARGET_PX} px tall: {links}"
    # each verdict banner shows its whole word, not "P" or "F"
    assert sorted(v["text"] for v in m["verdicts"]) == ["FAIL", "PASS"]
    assert not [v for v in m["verdicts"] if v["clipped"] or v["lines"] != 1], m["verdicts"]
    # the cards stack where two do not fit side by side, and never overflow
    assert all(0 <= c["left"] and c["right"] <= width for c in m["cards"]), m["cards"]
    if width < 2 * 360:
        assert m["cards"][1]["top"] > m["cards"][0]["top"], "two cards side by side on a narrow screen"
    # the controls a line operator needs, on screen at every size
    for selector in ("input.serial", "button.start"):
        box = _card(page, "1").locator(selector).bounding_box()
        assert box is not None and box["x"] >= 0 and box["x"] + box["width"] <= width
    if SHOTS:
        page.screenshot(path=f"{SHOTS}/station-{width}x{height}.png", full_page=True)
