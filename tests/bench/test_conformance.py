"""Conformance transcripts (PROTOCOL.md §9.2): sound against the codec, passed by the simulator on both links,
by a minimal board and a board without storage, and able to catch a drifted board."""

from __future__ import annotations

import json

import pytest

from bench.cli import main
from bench.integrations.conformance import load_transcripts, resolve, run_conformance
from firmware_protocol import messages as m
from firmware_protocol.framing import Frame, FrameDecoder
from tests.conftest import open_sim

# the conformance command's in-process boards on simulated time: the checks that wait out a reply which must not come
# (a long block, a retried request) and the boards' conversions pass at once; the answer-time tests keep real time
SIM = "simulated_time=true"
MINIMAL = "temperature_sensor=false&max_payload=256&max_averaging=8&reply_overtakes_stream=true&boot_ms=1500"
SAMPLE_VARIABLES = {"max_averaging": 8, "max_payload": 256, "cal_capacity": 1008, "axes_mask": 3, "unfitted_mask": 4,
                    "features": 4, "dac_half": 32768, "dac_half_neg": -32768, "version": 2, "boot_counter": 1,
                    "highest_version": 2, "spf_6": 40, "spf_10": 24, "spf_14": 17, "spf_18": 13, "spf_26": 9}


def _messages(value):
    if isinstance(value, dict):
        if "type" in value and value["type"] in m.MESSAGE_CLASSES:
            yield value
        for v in value.values():
            yield from _messages(v)
    elif isinstance(value, list):
        for v in value:
            yield from _messages(v)


def _concrete(message: dict) -> dict:
    """A wildcard replaced by a value of the field's kind, so the pure codec can build the message."""
    out = {}
    for key, value in message.items():
        if value == "*":
            value = "" if key in ("data", "serial_number") else ([] if key in ("sums", "samples") else 1)
        elif isinstance(value, list):
            value = [_concrete(v) if isinstance(v, dict) else v for v in value]
        out[key] = value
    return out


def _of(value):
    """{"of": V, "within": T} replaced by V: the message as the sensor model's board would send it."""
    if isinstance(value, dict):
        return value["of"] if set(value) == {"of", "within"} else {k: _of(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_of(v) for v in value]
    return value


def test_every_message_in_the_transcripts_is_one_the_codec_can_encode() -> None:
    transcripts = load_transcripts()
    assert len(transcripts) >= 30
    names = set()
    for t in transcripts:
        assert {"name", "section", "links", "destructive", "needs", "steps"} <= set(t)
        names.add(t["name"])
        steps = resolve(t["steps"], SAMPLE_VARIABLES)
        parts = [s["send"] for s in steps if "send" in s and "payload" not in s] + [s.get("expect") for s in steps]
        parts += [_of({**s["expect"], **s["expect_model"]}) for s in steps if "expect_model" in s]  # §9.3's values
        parts = [_of(p) for p in parts]
        for message in _messages(parts):
            if message["type"] in ("ErrorReply",) and message.get("detail") == "$version_range":
                message = {**message, "detail": 0x0201}
            encoded = m.message_from_dict(_concrete(message))
            if message["type"] not in ("RunSequenceReply", "ReadRawReply"):  # those need their masks to pack
                assert m.message_from_dict(m.message_to_dict(encoded)) == encoded
    assert len(names) == len(transcripts)  # names are unique: they are the conformance command's check names


def test_every_error_code_a_host_can_provoke_is_asserted() -> None:
    codes = set()
    for t in load_transcripts():
        for message in _messages(t["steps"]):
            if message["type"] == "ErrorReply":
                codes.add(message["code"])
    # BUSY (5) needs a slow memory and STORAGE_ERROR (8) a failing one: no transcript can provoke them on demand
    assert codes == set(range(1, 13)) - {5, 8}


@pytest.mark.parametrize("link", ["serial", "i2c"])
@pytest.mark.parametrize("query", ["profile=typical", "profile=ideal&axes=xyz&accelerometer=true", MINIMAL,
                                   "calibration_storage=false"])
def test_the_simulator_passes_every_transcript(link: str, query: str) -> None:
    if link == "i2c":
        query = query.replace("&reply_overtakes_stream=true", "")
    board, _ = open_sim(f"mock://?{query}", link=link)
    with board:
        results = run_conformance(board, destructive=True)
    failed = [r for r in results if r.result == "FAIL"]
    assert not failed, failed
    assert sum(r.result == "PASS" for r in results) >= (15 if link == "i2c" else 22)


def test_a_board_that_drifted_from_the_spec_fails_its_checks(monkeypatch) -> None:
    from mocks.firmware import BoardError, SimulatedBoard

    def stream_start_restarts(self, req):  # the old behaviour: STREAM_START while streaming was served
        self.stream = None
        return original(self, req)

    original = SimulatedBoard._on_stream_start
    monkeypatch.setattr(SimulatedBoard, "_on_stream_start", stream_start_restarts)
    monkeypatch.setattr(SimulatedBoard, "_on_read_temperature",
                        lambda self, req: (_ for _ in ()).throw(BoardError(m.ErrorCode.BUSY)))
    board, _ = open_sim("mock://?profile=typical")
    with board:
        results = {r.check: r for r in run_conformance(board)}
    assert results["stream_runs_and_stops"].result == "FAIL"
    seen = results["stream_runs_and_stops"].seen
    assert "STREAMING" in seen or "StreamStart" in seen
    assert results["read_temperature"].result == "FAIL"
    assert results["identify"].result == "PASS"


def test_conformance_command_table_json_and_exit_code(capsys) -> None:
    assert main(["conformance", "--port", f"mock://?profile=ideal&{SIM}"]) == 0
    out = capsys.readouterr().out
    assert "calibration_storage" in out and "SKIPPED" in out and "--destructive" in out
    assert main(["conformance", "--port", f"mock-i2c://?profile=ideal&{SIM}", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert rows and all(set(r) - {"figures"} == {"check", "section", "rules", "result", "seen"} for r in rows)
    timed = {r["check"]: r for r in rows}["answers_within_20_ms_plus_the_work"]  # serial only (R6-answer-measure)
    assert timed["result"] == "SKIPPED" and "figures" not in timed
    assert all(r["rules"] and all(rule.startswith("R") for rule in r["rules"]) for r in rows)  # ids of PROTOCOL.md
    assert {r["result"] for r in rows} <= {"PASS", "SKIPPED"}


def test_conformance_command_exits_1_on_a_failing_board(monkeypatch, capsys) -> None:
    from mocks.firmware import SimulatedBoard
    monkeypatch.setattr(SimulatedBoard, "_on_get_state", lambda self, req: (m.GetStateReply(9, 0, 0, 0, 0), 0.0))
    assert main(["conformance", "--port", f"mock://?profile=ideal&{SIM}", "--json"]) == 1
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    failed = [r for r in rows if r["result"] == "FAIL" and "polarity" in r["seen"]]
    assert failed
    for row in failed:  # the rule ids and section, and the failing step's bytes, decoded here by the codec
        assert row["rules"] and row["section"].startswith("§")
        sent = [f for f in FrameDecoder().feed(bytes.fromhex(row["sent_hex"])) if isinstance(f, Frame)]
        got = [m.decode_message(f) for f in FrameDecoder().feed(bytes.fromhex(row["received_hex"]))
               if isinstance(f, Frame)]
        assert any(f.msg_type == m.MessageType.GET_STATE for f in sent)
        assert any(isinstance(g, m.GetStateReply) and g.polarity == 9 for g in got)


def test_conformance_report_page_names_rules_and_bytes(monkeypatch, tmp_path, capsys) -> None:
    from mocks.firmware import SimulatedBoard
    monkeypatch.setattr(SimulatedBoard, "_on_get_state", lambda self, req: (m.GetStateReply(9, 0, 0, 0, 0), 0.0))
    page = tmp_path / "conformance.html"
    assert main(["conformance", "--port", f"mock://?profile=ideal&{SIM}", "--report", str(page)]) == 1
    text = page.read_text()
    assert "<!DOCTYPE html>" in text and "FAIL" in text and "R4.18-get-state" in text and "4.18" in text
    assert "sent" in text and "received" in text and "92" in text  # GET_STATE's reply type 0x92, in the dump
    code, _, err = main(["conformance", "--port", "mock://", "--report", str(tmp_path / "no" / "such" / "x.html")]), \
        None, capsys.readouterr().err
    assert code != 0 and "--report" in err and len(err.strip().splitlines()) == 1


# --- the answer time (PROTOCOL.md §6) -------------------------------------------------------------

ANSWER_CHECK = [t for t in load_transcripts() if t["name"] == "answers_within_20_ms_plus_the_work"]


def _line_ms(message: m.Message, seq: int = 0) -> float:
    """A frame's time on §6's 115200-baud line, 10 bits a byte, from its encoding."""
    return len(m.encode_message(message, seq, 0)) * 10 / 115200 * 1e3


@pytest.mark.parametrize("stall_ms, time_scale, result", [(0, 1.0, "PASS"), (45, 1.0, "FAIL"), (45, 2.0, "PASS")])
def test_the_answer_time_is_measured_and_judged_with_the_time_scale(stall_ms: int, time_scale: float,
                                                                    result: str) -> None:
    """R6-answer-time, R6-answer-measure: a board whose every reply is held stall_ms (the simulator's stall_ms,
    its own truth) is measured at that, less both frames' line time; PING's bound is (20 ms + no work) x S
    + the 20 ms allowance, so 45 ms is late for a real board (40 ms) and in time for an emulator at S = 2."""
    from bench.integrations.conformance import AnswerTiming
    board, _ = open_sim(f"mock://?profile=typical&stall_ms={stall_ms}")
    with board:
        (check,) = run_conformance(board, transcripts=ANSWER_CHECK, timing=AnswerTiming(time_scale=time_scale))
    figures = check.as_dict()["figures"]
    assert check.result == result, check.seen
    if result == "FAIL":  # the first step, PING, is late: its figure is the one reported
        ping = m.Ping(bytes.fromhex("0102030405060708"))
        line_ms = _line_ms(ping) + _line_ms(m.PingReply(ping.data))
        assert figures["request"] == "Ping" and figures["bound_ms"] == pytest.approx(40.0)
        assert figures["answer_ms"] == pytest.approx(stall_ms - line_ms, abs=0.2)
    else:  # the step closest to its bound; a stalled board's every answer is the stall, less a few ms of line
        assert stall_ms - 4.0 <= figures["answer_ms"] <= stall_ms + 0.2
        assert figures["bound_ms"] >= 20.0 * time_scale + 20.0


def test_conformance_command_time_scale_options(monkeypatch, capsys) -> None:
    """The command's --json names the answer-time check's rules, section and figures; --answer-allowance-ms and
    --time-scale widen the bound, a value out of range is one line. The stalled board runs on simulated time, so
    45 ms against bounds of 40, 50 and 60 ms is exact however loaded the host (in real time 45 within 50 is not)."""
    import bench.integrations.conformance as conformance
    monkeypatch.setattr(conformance, "load_transcripts", lambda: ANSWER_CHECK)
    stalled = "mock://?profile=typical&stall_ms=45&simulated_time=true"
    assert main(["conformance", "--port", stalled, "--json"]) == 1
    rows = {r["check"]: r for r in map(json.loads, capsys.readouterr().out.splitlines())}
    late = rows["answers_within_20_ms_plus_the_work"]
    assert late["result"] == "FAIL" and late["rules"] == ["R6-answer-time", "R6-answer-measure"]
    assert late["section"] == "§6" and late["figures"]["bound_ms"] == 40.0
    assert 41.0 < late["figures"]["answer_ms"] <= 45.0  # the stall, less both PING frames' line time (3.1 ms)
    assert late["sent_hex"] and late["received_hex"]
    for widen in (("--answer-allowance-ms", "30"), ("--time-scale", "2")):  # 45 ms within 20 + 30, 20 x 2 + 20
        assert main(["conformance", "--port", stalled, "--json", *widen]) == 0
        assert json.loads(capsys.readouterr().out)["result"] == "PASS"
    for flag, value in (("--time-scale", "0.5"), ("--time-scale", "nan"), ("--answer-allowance-ms", "-1")):
        assert main(["conformance", "--port", "mock://", flag, value]) == 2
        err = capsys.readouterr().err
        assert flag in err and "must be" in err and len(err.strip().splitlines()) == 1


# --- the conformance sensor model (PROTOCOL.md §9.3) ---------------------------------------------

def _model_code(magnetisation: int, field_a_per_m: float, offset_mv_per_v: float) -> int:
    """§9.3's formula, written here from the text: S = 16 (mV/V)/(kA/m), 5 V, gain 100, 62.5 uV a code."""
    bridge_mv_per_v = magnetisation * 16.0 * field_a_per_m / 1000.0 + offset_mv_per_v
    return round(bridge_mv_per_v / 1000.0 * 5.0 * 100.0 / (2.048 / 32768))


def _model_values(value):
    if isinstance(value, dict):
        if set(value) == {"of", "within"}:
            yield value
        for v in value.values():
            yield from _model_values(v)
    elif isinstance(value, list):
        for v in value:
            yield from _model_values(v)


def test_the_transcripts_model_values_follow_the_formula_of_9_3() -> None:
    import math
    earth_x = 48.0 * math.cos(math.radians(67.0))
    coil = 8192 / 32768 * 10.0 * 22.0
    codes = {_model_code(m_, earth_x + dx, 0.4) for m_ in (1, -1) for dx in (0.0, coil)}
    codes |= {_model_code(m_, dy, -0.6) for m_ in (1, -1) for dy in (0.0, -coil)}
    assert codes == {5601, 799, 12641, -6241, -4800, -11840, 2240}  # §9.3's table, worked by hand
    assert _model_code(1, earth_x + 32767 / 32768 * 220.0, 0.4) > 32767  # the clipped row
    seen = 0
    for t in load_transcripts():
        for value in _model_values([s.get("expect_model") for s in t["steps"]] + [s.get("expect") for s in t["steps"]] +
                                   [s.get("stream_check", {}).get("model_sample") for s in t["steps"]]):
            conversions = value["within"]  # ±1 code per conversion (§9.3)
            assert value["of"] % conversions == 0 and value["of"] // conversions in codes, (t["name"], value)
            seen += 1
    assert seen >= 25


@pytest.mark.parametrize("link", ["serial", "i2c"])
def test_the_simulator_runs_the_sensor_model_and_its_readings_are_checked(link: str) -> None:
    board, _ = open_sim("mock://?profile=conformance", link=link)
    with board:
        results = {r.check: r for r in run_conformance(board, destructive=True, sensor_model=True)}
    assert not [r for r in results.values() if r.result == "FAIL"], results
    assert results["sensor_model_conventions"].result == "PASS"


@pytest.mark.parametrize("query, check, says", [
    ("offset_x_mv_per_v=0.41", "flip_sets_the_polarity", "expected 799 ± 1"),  # 80 codes off
    ("offset_x_mv_per_v=0.41", "stream_runs_and_stops", "sample 0: sample[0] = 5681, expected 5601 ± 1"),
    ("temperature_c=25.5", "read_temperature", "expected 25000"),
    ("temperature_c=25.5", "stream_without_flip_keeps_the_polarity", "sample[1] = 2550, expected 2500"),
    ("heading_deg=180", "sensor_model_conventions", "expected 22404 ± 4"),  # the field reversed
])
def test_a_board_off_the_sensor_model_fails_its_reading_checks(query: str, check: str, says: str) -> None:
    board, _ = open_sim(f"mock://?profile=conformance&{query}")
    with board:
        results = {r.check: r for r in run_conformance(board, sensor_model=True)}
        plain = {r.check: r for r in run_conformance(board)}
    assert results[check].result == "FAIL" and says in results[check].seen, results[check]
    assert plain[check].result in ("PASS", "SKIPPED")  # without the model, readings are wildcards


def test_a_coil_pushing_the_wrong_way_fails_the_conventions_check(monkeypatch) -> None:
    """§10: a positive DAC code adds field along +axis. A board wired the other way is caught."""
    from mocks.firmware import SimulatedBoard
    original = SimulatedBoard._on_set_compensation

    def wired_the_other_way(self, req):  # the reply echoes the code; the coil's current flows reversed
        reply = original(self, req)
        self.sensor.dac_codes[req.axis] = -req.dac_code
        return reply

    monkeypatch.setattr(SimulatedBoard, "_on_set_compensation", wired_the_other_way)
    board, _ = open_sim("mock://?profile=conformance")
    with board:
        results = {r.check: r for r in run_conformance(board, sensor_model=True)}
    assert results["sensor_model_conventions"].result == "FAIL"
    assert "sums[0]" in results["sensor_model_conventions"].seen
    assert results["flip_sets_the_polarity"].result == "PASS"  # DAC 0: nothing else moves


def test_conformance_command_sensor_model_flag(capsys) -> None:
    assert main(["conformance", "--port", f"mock://?profile=conformance&{SIM}", "--sensor-model", "--json"]) == 0
    rows = {r["check"]: r for r in map(json.loads, capsys.readouterr().out.splitlines())}
    assert rows["sensor_model_conventions"]["result"] == "PASS"
    assert main(["conformance", "--port", f"mock://?profile=conformance&{SIM}", "--json"]) == 0
    rows = {r["check"]: r for r in map(json.loads, capsys.readouterr().out.splitlines())}
    assert rows["sensor_model_conventions"]["result"] == "SKIPPED"
    assert "--sensor-model" in rows["sensor_model_conventions"]["seen"]
    assert main(["conformance", "--port", f"mock://?profile=typical&{SIM}", "--sensor-model", "--json"]) == 1
