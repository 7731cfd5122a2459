"""Every documented command runs as written: each shell block of README.md and docs/*.md, run in a
scratch folder of its own against the simulator, as a reader would type it.

The conventions a block's text follows (docs/documented-commands.md says them for writers):

- A comment line right after a command is what the command prints: each such line must appear in its
  output (numbers stand for any number, "..." for anything, a trailing "<- note" is a note).
- A line ending in ``&`` runs in the background until the block ends. A command that runs until stopped
  (``heading`` without ``--count``, ``station serve``, ``capture --live``, ``mock --pty/--tcp``) is
  started, checked (it prints, its page answers) and stopped with Ctrl-C, as a reader would; it must exit
  0 or 130 (ABORTED) and print no traceback.
- Placeholders (/dev/pts/N, /dev/pts/A, /dev/pts/B, 127.0.0.1:PORT) are filled from what an earlier
  command of the block printed (``mock --pty``: its pty, ``control:`` and ``grbl:`` lines).
- A page's port (``--bind HOST:PORT``, or the default one) is replaced by a free one, so that runs in
  parallel do not collide.
- ``<!-- doc-test: skip REASON -->`` on the line before a block: it needs hardware or a lab server; the
  test is skipped with that reason. ``<!-- ci:install -->``, ``<!-- ci:test -->`` and ``<!-- ci:slow -->``
  blocks are what .ci/run runs; they are not run again here. Install lines (``pip install``, ``python3 -m venv``) are
  not run either: the environment under test is the one installed.
- No command may print a warning that its block does not show, and walkthroughs share no board:
  two blocks of one page never name the same ``nvm_file``.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
FENCE = re.compile(r"^(\s*)```(\w*)\s*$")
SHELL = {"sh", "bash", "shell", "console"}
SKIP = re.compile(r"<!--\s*doc-test:\s*skip\s+(.*?)\s*-->")
CI_MARK = re.compile(r"<!--\s*ci:(install|test|slow)\s*-->")
INSTALL = re.compile(r"\bpip install\b|-m venv\b")
UNTIL_STOPPED = (re.compile(r"compass-bench\s+(\S+\s+)*heading\b(?!.*--count)"),
                 re.compile(r"compass-bench\s+(\S+\s+)*station\s+serve\b"),
                 re.compile(r"compass-bench\s.*--live\b"),
                 re.compile(r"compass-bench\s+(\S+\s+)*mock\s+(.*\s)?--(pty|tcp)\b"))
PLACEHOLDER = re.compile(r"/dev/pts/[A-Z]\b|127\.0\.0\.1:PORT\b")
START_S = 60.0  # ceilings for a busy machine, never timing assertions
RUN_S = 300.0
STOP_S = 20.0


@dataclass(frozen=True)
class Command:
    text: str  # continuation lines joined
    line: int  # in the page
    shown: tuple[str, ...]  # the output lines the page shows for it


@dataclass(frozen=True)
class Block:
    page: str
    line: int
    commands: tuple[Command, ...]
    skip: str  # why it is not run here, or ""

    @property
    def name(self) -> str:
        return f"{self.page}:{self.line}"


def _commands(lines: list[tuple[int, str]]) -> tuple[Command, ...]:
    out: list[Command] = []
    pending: list[str] = []
    start = 0
    for number, raw in lines:
        text = raw.strip()
        if not pending and text.startswith("#"):
            if out:  # what the command before printed
                last = out[-1]
                out[-1] = Command(last.text, last.line, (*last.shown, text.lstrip("#").strip()))
            continue
        if not text and not pending:
            continue
        if not pending:
            start = number
        pending.append(text.rstrip("\\").strip())
        if not text.endswith("\\"):
            out.append(Command(" ".join(pending), start, ()))
            pending = []
    return tuple(out)


def page_blocks(path: Path) -> list[Block]:
    """The shell blocks of a page, with what the line before each says about it."""
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks: list[Block] = []
    i = 0
    while i < len(lines):
        match = FENCE.match(lines[i])
        if not match:
            i += 1
            continue
        start, lang = i, match.group(2)
        i += 1
        body: list[tuple[int, str]] = []
        while i < len(lines) and not FENCE.match(lines[i]):
            body.append((i + 1, lines[i]))
            i += 1
        i += 1
        if lang not in SHELL:
            continue
        before = next((lines[k] for k in range(start - 1, -1, -1) if lines[k].strip()), "")
        skip = ""
        if m := SKIP.search(before):
            skip = m.group(1)
        elif m := CI_MARK.search(before):
            skip = f"the README's ci:{m.group(1)} block: .ci/run runs it"
        blocks.append(Block(path.relative_to(REPO).as_posix(), start + 1, _commands(body), skip))
    return blocks


BLOCKS = [block for page in PAGES for block in page_blocks(page)]


def _strip_comment(command: str) -> str:
    """The command without a trailing '# ...' (outside quotes)."""
    quote = ""
    for k, ch in enumerate(command):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (k == 0 or command[k - 1].isspace()):
            return command[:k].rstrip()
    return command


def shown_pattern(text: str) -> re.Pattern[str]:
    """A shown output line as a pattern: numbers stand for any number, '...' for anything."""
    text = re.sub(r"\s+<-.*$", "", text).strip()
    parts = []
    for piece in re.split(r"(\.\.\.|\d+)", text):
        parts.append(".*" if piece == "..." else r"\d+" if piece.isdigit() else re.escape(piece))
    return re.compile(r"\s+".join("".join(parts).split(r"\ ")))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Running:
    command: Command
    text: str
    proc: subprocess.Popen
    log: Path
    readers: list[threading.Thread] = field(default_factory=list)

    def output(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


class BlockRun:
    """One block run in its own scratch folder."""

    def __init__(self, block: Block, scratch: Path) -> None:
        self.block = block
        self.scratch = scratch
        self.values: dict[str, str] = {}
        self.running: list[Running] = []
        self.env = dict(os.environ)
        venv_bin = str(Path(sys.executable).parent)
        self.env["PATH"] = f"{venv_bin}{os.pathsep}{self.env.get('PATH', '')}"
        self.env.pop("COMPASS_PORT", None)
        self.env["PYTHONUNBUFFERED"] = "1"
        # the reader's checkout: the venv as the README makes it, and the repository's files the pages name
        (scratch / ".venv").symlink_to(Path(sys.executable).parent.parent)
        for name in ("examples", "tests", "benchmarks", "docs", "firmware_protocol", "bench", "pyproject.toml"):
            (scratch / name).symlink_to(REPO / name)

    def fail(self, command: Command, why: str, output: str = "") -> None:
        tail = "\n".join(output.strip().splitlines()[-15:])
        pytest.fail(f"{self.block.page}, the block at line {self.block.line}, its command at line {command.line}:\n"
                    f"  {command.text}\n{why}" + (f"\n--- its output (last lines) ---\n{tail}" if tail else ""),
                    pytrace=False)

    def prepare(self, command: Command) -> str:
        text = _strip_comment(command.text)
        for key, value in self.values.items():
            text = text.replace(key, value)
        if missing := PLACEHOLDER.findall(text):
            self.fail(command, f"the placeholder {missing[0]} has no value: no earlier command of the block "
                               f"printed one (mock --pty prints its pty, 'control:' and 'grbl:')")
        text = re.sub(r"--bind\s+(\S+):\d+", lambda m: f"--bind {m.group(1)}:{_free_port()}", text)
        if ("station serve" in text or "--live" in text) and "--bind" not in text:
            background = text.endswith("&")
            text = text.rstrip("&").rstrip() + f" --bind 127.0.0.1:{_free_port()}" + (" &" if background else "")
        return text

    def run(self) -> None:
        try:
            for command in self.block.commands:
                self.one(command)
        except BaseException:
            for running in self.running:  # the block failed: its background commands go without a word
                if running.proc.poll() is None:
                    os.killpg(running.proc.pid, signal.SIGKILL)
                    running.proc.wait()
            raise
        self.stop_all()

    def one(self, command: Command) -> None:
        raw = _strip_comment(command.text)
        if INSTALL.search(raw):
            return  # the environment under test is the one installed (module docstring)
        if re.fullmatch(r"(export\s+)?([A-Za-z_]\w*=\S+\s*)+", raw):
            self.assign(raw)
            return
        text = self.prepare(command)
        if text.endswith("&") or any(p.search(text) for p in UNTIL_STOPPED):
            self.start(command, text.rstrip("&").rstrip())
            return
        try:
            done = subprocess.run(["bash", "-c", text], cwd=self.scratch, env=self.env, capture_output=True,
                                  text=True, timeout=RUN_S, stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            self.fail(command, f"it did not finish within {RUN_S:g} s")
        output = done.stdout + done.stderr
        if done.returncode != 0:
            self.fail(command, f"it exited {done.returncode}", output)
        self.check_output(command, output)

    def assign(self, raw: str) -> None:
        names = re.findall(r"([A-Za-z_]\w*)=", raw.removeprefix("export "))
        script = raw + "; " + "; ".join(f'printf "%s\\0" "${name}"' for name in names)
        values = subprocess.run(["bash", "-c", script], env=self.env, capture_output=True, text=True,
                                check=True).stdout.split("\0")
        self.env.update(zip(names, values, strict=False))

    def check_output(self, command: Command, output: str) -> None:
        if "Traceback (most recent call last)" in output:
            self.fail(command, "it printed a traceback", output)
        lines = output.splitlines()
        for shown in command.shown:
            pattern = shown_pattern(shown)
            if not any(pattern.search(line) for line in lines):
                self.fail(command, f"the page shows the output line\n  # {shown}\nand the command printed no such "
                                   f"line", output)
        patterns = [shown_pattern(s) for s in command.shown]
        for line in lines:
            if "warning:" in line and not any(p.search(line) for p in patterns):
                self.fail(command, f"it printed a warning the page does not show:\n  {line}", output)

    def start(self, command: Command, text: str) -> None:
        log = self.scratch / f".doc-test-{len(self.running)}.log"
        with open(log, "w") as out:
            proc = subprocess.Popen(["bash", "-c", f"exec {text}"], cwd=self.scratch, env=self.env, stdout=out,
                                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                                    preexec_fn=_die_with_parent)
        running = Running(command, text, proc, log)
        self.running.append(running)
        self.wait_started(running)

    def wait_until(self, running: Running, ready, what: str, limit_s: float = START_S) -> None:
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline:
            if ready(running.output()):
                return
            if running.proc.poll() is not None:
                if ready(running.output()):
                    return
                self.fail(running.command, f"it ended (exit {running.proc.returncode}) before {what}",
                          running.output())
            time.sleep(0.1)
        self.fail(running.command, f"not {what} within {limit_s:g} s", running.output())

    def wait_started(self, running: Running) -> None:
        text = running.text
        if re.search(r"\bmock\s", text) and re.search(r"--(pty|tcp)\b", text):
            needs = ["control: "] + (["grbl: "] if "--grbl" in text else [])
            self.wait_until(running, lambda out: all(n in out for n in needs), "it printed where it serves")
            out = running.output()
            first = out.splitlines()[0].strip()
            self.values.setdefault("/dev/pts/N", first)
            self.values.setdefault("/dev/pts/A", first)
            self.values["127.0.0.1:PORT"] = re.search(r"control: (\S+)", out).group(1)  # type: ignore[union-attr]
            if m := re.search(r"grbl: (\S+)", out):
                self.values["/dev/pts/B"] = m.group(1)
        elif "station serve" in text:
            self.wait_until(running, lambda out: re.search(r"station page.*: (http://\S+)", out) is not None,
                            "it printed its page's address")
            url = re.search(r"station page.*: (http://\S+)", running.output()).group(1)  # type: ignore[union-attr]
            browser = urllib.request.build_opener(urllib.request.HTTPCookieProcessor())  # ?token= sets a cookie
            page = browser.open(url, timeout=10).read().decode()
            if "compass-bench station" not in page:
                self.fail(running.command, f"its page {url} is not the station page", running.output())
        elif "--live" in text:
            self.wait_until(running, lambda out: re.search(r"page: (http://\S+)", out) is not None,
                            "it printed its page's address")
            url = re.search(r"page: (http://\S+)", running.output()).group(1)  # type: ignore[union-attr]
            reader = threading.Thread(target=_watch, args=(url.split("?")[0].rstrip("/") + "/events",), daemon=True)
            reader.start()  # a browser opens the page: the capture starts
            running.readers.append(reader)
            self.wait_until(running, lambda out: "capture: done" in out, "the capture was done", RUN_S)
        else:
            self.wait_until(running, lambda out: out.strip() != "", "it printed anything")

    def stop_all(self) -> None:
        for running in reversed(self.running):  # the last one started first: the heading, then its simulator
            if running.proc.poll() is None:
                time.sleep(0.5)  # a reader watches it for a moment, then presses Ctrl-C
                os.killpg(running.proc.pid, signal.SIGINT)
            try:
                code = running.proc.wait(timeout=STOP_S)
            except subprocess.TimeoutExpired:
                os.killpg(running.proc.pid, signal.SIGKILL)
                running.proc.wait()
                self.fail(running.command, f"it did not stop within {STOP_S:g} s of Ctrl-C", running.output())
            if code not in (0, 130):
                self.fail(running.command, f"it exited {code} on Ctrl-C (0 or 130 expected)", running.output())
            self.check_output(running.command, running.output())
        self.running.clear()


def _die_with_parent() -> None:
    """In the child: a background command ends when the test that started it does, even when the test is
    killed and cannot stop it (Linux's PR_SET_PDEATHSIG; elsewhere nothing)."""
    if sys.platform.startswith("linux"):
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1


def _watch(url: str) -> None:
    """Hold the page's event stream open, as a browser does."""
    try:
        with urllib.request.urlopen(url, timeout=RUN_S) as stream:
            while stream.read(1024):
                pass
    except Exception:  # the command stopped (Ctrl-C) and closed the stream: the browser's tab stays
        pass


def _skip_reason(block: Block) -> str:
    if block.skip:
        return f"{block.name}: {block.skip}"
    if all(INSTALL.search(c.text) for c in block.commands):
        return f"{block.name}: install lines only; the environment under test is the one installed"
    return ""


def _run_block(block: Block, scratch: Path) -> str:
    """Run one block; '' when it ran as written, else why not (the failure's message)."""
    try:
        BlockRun(block, scratch).run()
    except pytest.fail.Exception as exc:
        return str(exc.msg)
    return ""


def _real_time(block: Block) -> bool:
    """A block whose simulated hardware keeps real time (a simulated GRBL turning the board): run alone, as
    on a reader's machine; under a loaded CPU its host timestamps lag the table and a capture is refused."""
    return any("--grbl" in c.text for c in block.commands)


PARALLEL_BLOCKS = 4  # the other blocks mostly wait on their simulators: four at once on two cores


@pytest.fixture(scope="session")
def block_outcome(request, tmp_path_factory):
    """The outcome of a block. The suite runs in one process (README's command): on first use the selected
    blocks run, the real-time ones alone first, then the others four at a time, so the pages' commands
    cost the suite far less than their sum; under xdist (its workers share out the blocks) each runs when
    asked."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        yield lambda block: _run_block(block, tmp_path_factory.mktemp("doc"))
        return
    from concurrent.futures import Future, ThreadPoolExecutor

    futures: dict[str, Future[str]] = {}

    def run_all(blocks: list[Block]) -> None:
        for block in [b for b in blocks if _real_time(b)]:
            futures[block.name].set_result(_run_block(block, tmp_path_factory.mktemp("doc")))
        with ThreadPoolExecutor(PARALLEL_BLOCKS) as pool:
            for block in [b for b in blocks if not _real_time(b)]:
                pool.submit(lambda b=block: futures[b.name].set_result(_run_block(b, tmp_path_factory.mktemp("doc"))))

    coordinator: list[threading.Thread] = []

    def outcome(block: Block) -> str:
        if not coordinator:
            selected = [item.callspec.params["block"] for item in request.session.items
                        if item.originalname == "test_documented_block_runs_as_written"]
            runnable = [b for b in selected if not _skip_reason(b)]
            futures.update({b.name: Future() for b in runnable})
            coordinator.append(threading.Thread(target=run_all, args=(runnable,), daemon=True))
            coordinator[0].start()
        return futures[block.name].result()

    yield outcome
    if coordinator:
        coordinator[0].join()


@pytest.mark.parametrize("block", BLOCKS, ids=[b.name for b in BLOCKS])
def test_documented_block_runs_as_written(block: Block, block_outcome) -> None:
    if reason := _skip_reason(block):
        pytest.skip(reason)
    if failure := block_outcome(block):
        pytest.fail(failure, pytrace=False)


def test_walkthroughs_share_no_board() -> None:
    """A reader who follows a page top to bottom in one folder must not find one walkthrough's board in
    another's: every nvm_file a page names belongs to one block."""
    for page in PAGES:
        owners: dict[str, str] = {}
        for block in page_blocks(page):
            for name in {m for c in block.commands for m in re.findall(r"nvm_file=([^&\"'\s]+)", c.text)}:
                assert name not in owners, f"{page.name}: nvm_file={name} in the blocks at {owners[name]} and " \
                                           f"{block.name}: a reader following both gets one board's record in the other"
                owners[name] = block.name


def test_the_conventions_hold_for_every_block() -> None:
    """The test knows every block it finds: a shell block is run or skipped with a reason, never ignored."""
    assert len(BLOCKS) >= 15
    names = [b.name for b in BLOCKS]
    assert len(names) == len(set(names))
    for block in BLOCKS:
        assert block.commands, f"{block.name}: an empty shell block"
        for command in block.commands:
            shlex.split(_strip_comment(command.text).rstrip("&"))  # a quote left open is a broken example
