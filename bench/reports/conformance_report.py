"""The HTML page of a conformance run (compass-bench conformance --report FILE), for a firmware team's ticket.

It names the board (IDENTIFY), the host and the time, then every check with the PROTOCOL.md rule ids
and section it exercises, its result and what was seen; a failed check also shows the bytes sent and
received in its failing step (hex). One self-contained file: no script, no external style.
"""

from __future__ import annotations

import datetime as _dt
import html
from collections.abc import Mapping, Sequence
from typing import Any

HEX_WRAP = 64  # hex digits a line in the byte dumps


def _hex_block(data: str) -> str:
    if not data:
        return "<em>nothing</em>"
    lines = [" ".join(data[i:i + 2] for i in range(j, min(j + HEX_WRAP, len(data)), 2))
             for j in range(0, len(data), HEX_WRAP)]
    return "<pre>" + html.escape("\n".join(lines)) + "</pre>"


def _row(check: Mapping[str, Any]) -> str:
    result = str(check["result"])
    rules = ", ".join(f"<code>{html.escape(r)}</code>" for r in check.get("rules", ()))
    cells = [html.escape(str(check["check"])), rules, html.escape(str(check["section"])),
             f'<span class="{result.lower()}">{html.escape(result)}</span>', html.escape(str(check["seen"]))]
    row = "<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>"
    if result == "FAIL":
        row += (f'<tr class="bytes"><td colspan="5"><b>sent</b>{_hex_block(str(check.get("sent_hex", "")))}'
                f'<b>received</b>{_hex_block(str(check.get("received_hex", "")))}</td></tr>')
    return row


def render(checks: Sequence[Mapping[str, Any]], board: Mapping[str, Any], *, port: str, command: str,
           when: _dt.datetime | None = None) -> str:
    """The page: ``checks`` as ``CheckResult.as_dict()`` gives them, ``board`` the IDENTIFY figures."""
    when = when or _dt.datetime.now(_dt.UTC)
    counts = {k: sum(1 for c in checks if c["result"] == k) for k in ("PASS", "FAIL", "SKIPPED")}
    verdict = "FAIL" if counts["FAIL"] else "PASS"
    identity = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
                       for k, v in board.items())
    failed = [c for c in checks if c["result"] == "FAIL"]
    broken = sorted({r for c in failed for r in c.get("rules", ())})
    summary = (f"{counts['PASS']} passed, {counts['FAIL']} failed, {counts['SKIPPED']} skipped"
               + (f"; rules the failed checks exercise: {', '.join(broken)}" if broken else ""))
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Conformance {verdict}: {html.escape(str(board.get(
        "serial_number", "")))}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; }} table {{ border-collapse: collapse; }}
td, th {{ border: 1px solid #bbb; padding: 0.25em 0.5em; vertical-align: top; text-align: left; }}
.pass {{ color: #176d2b; font-weight: bold; }} .fail {{ color: #b00020; font-weight: bold; }}
.skipped {{ color: #666; }} tr.bytes td {{ background: #fff4f4; }} pre {{ margin: 0.2em 0 0.6em; }}
</style></head><body>
<h1>PROTOCOL.md conformance: <span class="{verdict.lower()}">{verdict}</span></h1>
<p>{html.escape(summary)}</p>
<p>Port <code>{html.escape(port)}</code>, {html.escape(when.strftime("%Y-%m-%d %H:%M:%S UTC"))};
command <code>{html.escape(command)}</code>. Rule ids are those of PROTOCOL.md (<code>[R…]</code>); a failed
check shows the bytes of its failing step, serial frames as sent and received (COBS, delimiters
included), or over I2C the request and reply payloads, each after its message type byte.</p>
<h2>Board</h2><table>{identity}</table>
<h2>Checks</h2>
<table><tr><th>check</th><th>rules</th><th>section</th><th>result</th><th>seen</th></tr>
{"".join(_row(c) for c in checks)}
</table></body></html>
"""
