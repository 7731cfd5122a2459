"""The C firmware on emulated microcontrollers, for the tests: build, boot, talk, measure.

- Cortex-M3: ``firmware_protocol/c/ports/lm3s6965`` under ``qemu-system-arm -M lm3s6965evb``;
  UART0 (the protocol) on a pty, UART1 (the console) on a Unix socket.
- ATmega328P: ``firmware_protocol/c/ports/atmega328p`` under libsimavr (``kmz_simavr``), its UART on a pty.

The toolchains are Debian's (gcc-arm-none-eabi, libnewlib-arm-none-eabi, qemu-system-arm, gcc-avr,
avr-libc, simavr, libsimavr-dev); ``.ci/run`` installs them and builds the ports (COMPASS_MCU_BUILD).
Without them the tests skip and say which package is missing; under CI they fail instead.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from drivers.board import CompassBoard
    from firmware_protocol.messages import StreamData

ROOT = Path(__file__).resolve().parents[1]
PORTS = ROOT / "firmware_protocol" / "c" / "ports"


def need(*tools: tuple[str, str]) -> None:
    """Skip (fail under CI) unless every (program, Debian package) is installed."""
    missing = [package for program, package in tools if not (shutil.which(program) or Path(program).exists())]
    if missing:
        why = f"needs {', '.join(missing)} (apt-get install {' '.join(missing)}; .ci/run installs them)"
        if os.environ.get("CI") or os.environ.get("COMPASS_MCU_BUILD"):
            pytest.fail(why)
        pytest.skip(why)


def build(port: str, build_dir: Path | None = None) -> Path:
    """``make`` the port (into COMPASS_MCU_BUILD/<port> when CI built it already); the build directory."""
    prebuilt = os.environ.get("COMPASS_MCU_BUILD")
    out = Path(prebuilt) / port if prebuilt else (build_dir or PORTS / port / "build")
    subprocess.run(["make", "-s", "-C", str(PORTS / port), f"BUILD={out}"], check=True, capture_output=True,
                   text=True)
    return out


class Console:
    """A line console on a Unix socket (the Cortex-M3's UART1)."""

    def __init__(self, path: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX)
        self.sock.settimeout(10.0)
        self.sock.connect(path)
        self.buffer = b""

    BANNER = "kmz board ready"  # printed at every boot

    def command(self, line: str) -> str:
        self.sock.sendall(line.encode() + b"\n")
        while True:
            while b"\n" not in self.buffer:
                chunk = self.sock.recv(256)
                if not chunk:
                    raise ConnectionError("the console closed")
                self.buffer += chunk
            reply, self.buffer = self.buffer.split(b"\n", 1)
            if reply.decode() != self.BANNER:
                return reply.decode()

    def close(self) -> None:
        self.sock.close()


# QEMU's virtual clock, the part's time. The plain one is the host's clock with the guest's CPU as fast as the
# host lets it: a loaded host delays SysTick's interrupts, their ticks are lost, and a stream at the advertised
# minimum period dropped 1.5-6 % of its samples on a loaded host. The instruction counter at a fixed rate (ICOUNT:
# one instruction each 8 ns, 125 MIPS, faster than the part's 12.5 MHz) is what benchmarks/qemu_clock.py and
# stream_rate.py measure under load, but the tests keep the plain clock: under ICOUNT on a quiet host the
# part stopped answering after a calibration rewrite of an erased page (CAL_INFO, then PING, unanswered: the
# whole module failed in a quiet CI run), which is not understood yet. With ICOUNT a stretch of work takes the same
# virtual time however busy the host is, so the firmware's budget per sample is the same on every run (0 drops
# at the advertised period, quiet and beside two CPU hogs); sleep=on lets virtual time follow the host's clock
# while the core sleeps in WFI. shift=auto tunes the rate to the host instead: the CPU slows with the host's
# load, and its streams drop. The part's clock still falls behind the wall clock when the host cannot run QEMU
# as fast as the instructions ask (benchmarks/qemu_clock.py: idle and streaming). The wall clock matters to one
# check: the conformance transcript's stream wants 10 samples of a 5 ms stream within 120 ms of wall time, so
# it fails when the part's clock falls below 0.42 of the wall clock (a host loaded by other work).
ICOUNT = ("-icount", "shift=3,sleep=on")
ICOUNT_AUTO = ("-icount", "shift=auto")

# PROTOCOL.md R6-answer-measure: the emulators' clocks run below wall time when the host is loaded, so their answer
# times are judged at a time scale of 3 (the board's 20 ms plus the work allowed three times as long, + the 20 ms
# allowance). Measured on this 2-core machine (the timed transcript, 10-20 rounds, each answer once, less the line
# time): quiet (load 2.5) the slowest answers were 0.5x the bound at scale 1 on both (Cortex-M3: READ_RAW of 16 in
# 11.7 ms of 23.2; ATmega328P: 24.1 ms of 46.6); beside two CPU hogs single answers reached 1.5x (Cortex-M3 35.2 ms
# of 23.2) and 1.1x (ATmega328P 51.0 ms of 46.6). At load 10 (the machine shared by a team's test runs) the check's
# own figure, the fastest of the tries for the step closest to its bound, reached 0.96 of the scale-1 bound on the
# Cortex-M3 (RUN_SEQUENCE 43.4 ms of 45.1; at scale 2, in 8 runs, at most 33.6 ms of 70.2) and 0.47 on the
# ATmega328P (READ_RAW 31.3 ms of 66.6); and once, beside the AVR module's tests at load 9, the Cortex-M3 was over
# scale 2 on every try (a stream check failed with it: QEMU starved), hence 3. A PING answered after more than
# 80 ms (4x §6's 20 ms) is still a FAIL.
EMULATOR_TIMING = ("--time-scale", "3")  # compass-bench conformance
EMULATOR_SUITE_TIMING = ("--compass-time-scale", "3")  # the board suite


class Qemu:
    """qemu-system-arm running the Cortex-M3 firmware; ``port`` is the protocol UART's pty."""

    def __init__(self, elf: Path, qemu_args: tuple[str, ...] = ()) -> None:
        self.dir = tempfile.mkdtemp(prefix="kmz-qemu-")
        console = os.path.join(self.dir, "console.sock")
        self.proc = subprocess.Popen(
            ["qemu-system-arm", *qemu_args, "-M", "lm3s6965evb", "-display", "none", "-monitor", "none",
             "-serial", "pty",
             "-chardev", f"socket,id=console,path={console},server=on,wait=off", "-serial", "chardev:console",
             "-kernel", str(elf)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        found = re.search(r"(/dev/pts/\d+)", line)
        if not found:
            self.proc.kill()
            raise RuntimeError(f"qemu did not say where its UART is: {line!r}")
        self.port = found.group(1)
        # held open for QEMU's lifetime: a pty whose other side is closed makes QEMU drop and stall
        self._hold = os.open(self.port, os.O_RDWR | os.O_NOCTTY)
        deadline = time.monotonic() + 10
        while not os.path.exists(console):
            if time.monotonic() > deadline:
                raise RuntimeError("qemu's console socket did not appear")
            time.sleep(0.01)
        self.console = Console(console)
        wait_ready(self.port)

    def close(self) -> None:
        self.console.close()
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        os.close(self._hold)
        shutil.rmtree(self.dir, ignore_errors=True)


def stop_and_drain(board: CompassBoard, frames: list[StreamData]) -> tuple[int, int]:
    """STREAM_STOP, then read on (into ``frames``) until every sample its reply counts as sent has come, or
    10 s pass with nothing (a loaded machine may be slow); the reply's (sent, dropped)."""
    sent, dropped = board.stop_stream()
    quiet = 0
    while sum(f.sample_count for f in frames) < sent and quiet < 10:
        more = board.stream_frames(1.0)
        quiet = 0 if more else quiet + 1
        frames += more
    return sent, dropped


def wait_ready(port: str) -> None:
    """Until the board answers: QEMU notices that a pty's other side opened only on its next poll."""
    from drivers.board import open_board
    from drivers.errors import DeviceError
    try:
        with open_board(port, timeout_s=2.0):
            pass
    except DeviceError:
        pass  # it answered (an ERROR reply is an answer)


def sizes(elf: Path, size_tool: str) -> dict[str, int]:
    """Section sizes (``size -A``)."""
    out = subprocess.run([size_tool, "-A", str(elf)], check=True, capture_output=True, text=True).stdout
    result = {}
    for row in out.splitlines():
        parts = row.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            result[parts[0]] = int(parts[1])
    return result


def symbol_sizes(path: Path, nm_tool: str) -> dict[str, tuple[str, int]]:
    """Data symbols (nm -S): name -> (section letter, size)."""
    out = subprocess.run([nm_tool, "-S", str(path)], check=True, capture_output=True, text=True).stdout
    result = {}
    for row in out.splitlines():
        parts = row.split()
        if len(parts) == 4 and parts[2].lower() in "bdg":
            result[parts[3]] = (parts[2], int(parts[1], 16))
    return result


def memory_bounds(port: str) -> dict[str, int]:
    """The bounds firmware_protocol/c/memory.json sets for a port's figures (README.md's table shows them)."""
    import json
    return json.loads((ROOT / "firmware_protocol" / "c" / "memory.json").read_text())[port]["bounds"]


def over_bounds(figures: dict[str, object], bounds: dict[str, int]) -> dict[str, tuple[object, int]]:
    """Each bounded figure above its bound: name -> (measured, bound)."""
    return {name: (figures[name], bound) for name, bound in bounds.items()
            if not isinstance(figures[name], int) or figures[name] > bound}  # type: ignore[operator]


def unlinked(build_dir: Path) -> set[str]:
    """The objects a port's Makefile compiles for the warnings only (the ARM port's i2c.o, both ports' heading.o):
    those its linker map does not name."""
    linked = "".join(m.read_text(errors="replace") for m in build_dir.glob("*.map"))
    return {o.stem for o in build_dir.glob("*.o") if f"/{o.name}" not in linked and f" {o.name}" not in linked}


class Simavr:
    """The ATmega328P firmware under libsimavr (``kmz_simavr``): ``port`` is its UART's pty, ``i2c`` the port string
    of its TWI with the runner as the host's I2C master (``i2c-tcp://127.0.0.1:PORT``, PROTOCOL.md §7.7),
    ``control`` its control endpoint (PROTOCOL.md §8), the image the Intel HEX file a user flashes
    (``kmz_atmega328p.hex``).

    With ``eeprom`` the part's EEPROM is loaded from that file (erased when there is none), and
    :meth:`close` is a power cut: the runner stops at once and saves the EEPROM as it is at that instant,
    queued bytes not yet written lost, so the next runner on the same file powers up what a real part would.
    """

    def __init__(self, build_dir: Path, image: str = "kmz_atmega328p.hex", eeprom: Path | None = None,
                 time_scale: int = 1) -> None:
        """``time_scale``: the part's clock runs that many times slower than the wall clock (kmz_simavr -s)."""
        argv = [str(build_dir / "kmz_simavr"), "-s", str(time_scale), str(build_dir / image)]
        self.proc = subprocess.Popen([*argv, str(eeprom)] if eeprom else argv,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        self.port = ""
        self.i2c = ""
        self.control = ""
        for _ in range(10):  # simavr may say what it loaded first
            line = self.proc.stdout.readline()
            if line.startswith("/dev/"):
                self.port = line.strip()
            elif line.startswith("i2c: "):
                self.i2c = line.split(" ", 1)[1].strip()
            elif line.startswith("control: "):
                self.control = line.split(" ", 1)[1].strip()
                break
            if not line:
                break
        if not self.port or not self.i2c or not self.control:
            self.proc.kill()
            why = self.proc.stderr.read() if self.proc.stderr else ""
            raise RuntimeError(f"kmz_simavr did not say where its UART and control endpoint are: {why}")
        self._control: socket.socket | None = None
        self._control_buffer = b""
        wait_ready(self.port)

    def command(self, line: str) -> str:
        """One control-endpoint command, its answer line (``ok ...`` or ``error ...``); a connection the
        endpoint closed after 10 s idle (PROTOCOL.md §8) is opened again."""
        for _ in range(2):
            if self._control is None:
                host, port = self.control.rsplit(":", 1)
                self._control = socket.create_connection((host, int(port)), timeout=10.0)
                self._control_buffer = b""
            answer = self._exchange(self._control, line)
            if answer is not None and not answer.startswith("error idle"):
                return answer
            self._control.close()
            self._control = None
        raise ConnectionError("kmz_simavr's control endpoint closed the connection twice")

    def _exchange(self, sock: socket.socket, line: str) -> str | None:
        try:
            sock.sendall(line.encode() + b"\n")
            while b"\n" not in self._control_buffer:
                chunk = sock.recv(4096)
                if not chunk:
                    return None
                self._control_buffer += chunk
        except (BrokenPipeError, ConnectionResetError):
            return None
        answer, self._control_buffer = self._control_buffer.split(b"\n", 1)
        return answer.decode()

    def report(self) -> dict[str, int]:
        """The runner's figures: the painted stack's high-water mark, part-protocol violations, UART bytes, cycles."""
        assert self.proc.stdout is not None
        self.proc.send_signal(signal.SIGUSR1)
        figures: dict[str, int] = {}
        while "cycle" not in figures:
            words = self.proc.stdout.readline().split()
            if not words:
                raise RuntimeError("kmz_simavr stopped")
            figures.update({words[i]: int(words[i + 1]) for i in range(0, len(words) - 1, 2)})
        return figures

    def close(self) -> tuple[int, str]:
        """Stop the runner: its exit status (3 when the firmware broke a part's protocol) and its stderr."""
        if self._control is not None:
            self._control.close()
        self.proc.terminate()
        try:
            _, err = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        return self.proc.returncode, err or ""


HAL_CALLBACKS = ("read_adc", "write_dac", "flip_pulse", "temperature", "accel", "delay_us", "now_us", "send",
                 "reply_in_flight", "reset", "flash_read", "flash_erase_page", "flash_program", "ee_read", "ee_erase",
                 "ee_program", "ee_busy")


def largest_stack_frames(build_dir: Path, count: int = 5) -> list[tuple[str, int]]:
    """The ``count`` largest frames -fstack-usage reports for the image's objects, largest first."""
    frames = []
    skip = unlinked(build_dir)
    for su in build_dir.glob("*.su"):
        if su.stem in skip:
            continue
        for row in su.read_text().splitlines():
            where, size, _kind = row.rsplit("\t", 2)
            frames.append((where.rsplit(":", 1)[-1], int(size)))
    return sorted(frames, key=lambda f: -f[1])[:count]


def object_frames(build_dir: Path, stem: str) -> dict[str, int]:
    """Every frame -fstack-usage reports for one object of the port's build, linked or only compiled."""
    rows = (row.rsplit("\t", 2) for row in (build_dir / f"{stem}.su").read_text().splitlines())
    return {where.rsplit(":", 1)[-1]: int(size) for where, size, _kind in rows}


_FUNCTION = re.compile(r"^([0-9a-f]+) <([^>]+)>:$")
_INSN = re.compile(r"^\s+[0-9a-f]+:\s+(\S+)\s*(.*)$")
_TARGET = re.compile(r"^[0-9a-f]+ <([^+>]+)>$")


def _pushed_bytes(op: str, args: str) -> int | None:
    """Bytes one Thumb-2 instruction takes from the stack; None when it cannot be bounded (sub sp, rN)."""
    if op in ("push", "push.w", "stmdb", "stmdb.w", "vpush") and (op[0] != "s" or args.startswith("sp!")):
        regs = args[args.index("{") + 1:args.index("}")].replace(" ", "").split(",")
        count = 0
        for reg in regs:
            if "-" in reg:  # a range, d8-d15 or r4-r11
                first, last = reg.split("-")
                count += int(last[1:]) - int(first[1:]) + 1
            else:
                count += 1
        return count * (8 if op == "vpush" and regs[0].startswith("d") else 4)
    pre = re.search(r"\[sp, #-(\d+)\]!", args)
    if pre:
        return int(pre.group(1))
    if op.startswith("sub") and re.match(r"sp, (sp, )?#\d+", args):
        return int(args.rsplit("#", 1)[1].split()[0])
    if op.startswith("sub") and re.match(r"sp, (sp, )?r", args):
        return None
    return 0


def image_functions(elf: Path, objdump: str = "arm-none-eabi-objdump") -> dict[str, tuple[int | None, set[str], bool]]:
    """Each function of the linked image, from its disassembly: (the bytes its code takes from the stack,
    None when unbounded; the functions it calls or tail-branches to; whether it calls through a register).

    This covers what -fstack-usage cannot: the library's functions (libgcc, newlib) and the calls the
    compiler emits itself (memcpy for a struct copy, 64-bit division). Every decrement of sp in a
    function is added up, as if no path gave any back: an upper bound."""
    out = subprocess.run([objdump, "-d", "--no-show-raw-insn", str(elf)], check=True, capture_output=True,
                         text=True).stdout
    functions: dict[str, tuple[int | None, set[str], bool]] = {}
    name = ""
    frame: int | None = 0
    callees: set[str] = set()
    indirect = False
    for line in [*out.splitlines(), "ffffffff <end>:"]:
        head = _FUNCTION.match(line)
        if head:
            if name:
                functions[name] = (frame, callees, indirect)
            name, frame, callees, indirect = head.group(2), 0, set(), False
            continue
        insn = _INSN.match(line)
        if not insn or not name:
            continue
        op, args = insn.group(1), insn.group(2).split(";")[0].split("@")[0].strip()
        pushed = _pushed_bytes(op, args)
        frame = None if pushed is None or frame is None else frame + pushed
        target = _TARGET.match(args)
        if (op.startswith("bl") and op != "blx") or (op.startswith("b") and target):
            if target and target.group(1) != name:
                callees.add(target.group(1))
        elif op == "blx":
            indirect = True
    return functions


def table_targets(elf: Path, symbol: str, nm: str = "arm-none-eabi-nm",
                  objdump: str = "arm-none-eabi-objdump") -> set[str]:
    """The functions whose addresses a constant table (``symbol``) holds: a dispatch table's handlers."""
    listing = subprocess.run([nm, "-S", str(elf)], check=True, capture_output=True, text=True).stdout
    functions, where = {}, None
    for row in listing.splitlines():
        parts = row.split()
        if len(parts) >= 3 and parts[-2].lower() == "t":
            functions[int(parts[0], 16) | 1] = parts[-1]
        if len(parts) == 4 and parts[3] == symbol:
            where = (int(parts[0], 16), int(parts[1], 16))
    if where is None:
        raise RuntimeError(f"{elf.name} has no table {symbol}")
    dump = subprocess.run([objdump, "-s", f"--start-address={where[0]}", f"--stop-address={where[0] + where[1]}",
                           str(elf)], check=True, capture_output=True, text=True).stdout
    rows = (re.match(r"^ [0-9a-f]+ (.{35})", row) for row in dump.splitlines())  # 4 groups, then the text
    data = b"".join(bytes.fromhex(row.group(1).replace(" ", "")) for row in rows if row)
    words = {int.from_bytes(data[i:i + 4], "little") for i in range(0, len(data) - 3, 4)}
    return {functions[w] for w in words if w in functions}


def worst_call_path(build_dir: Path, root: str = "main", handlers: tuple[str, ...] = (),
                    callbacks: tuple[str, ...] = HAL_CALLBACKS, elf: Path | None = None,
                    tables: dict[str, str] | None = None) -> tuple[int, list[str]]:
    """The deepest stack path gcc's -fcallgraph-info=su files allow, from ``root``, plus the worst handler.

    A call through a function pointer may reach any of ``callbacks`` (the HAL's functions), the
    receiver's (kmz_receiver_feed) reaches the board's block handler, and a function named in ``tables``
    (caller -> a constant table in ``elf``) any function that table holds; an interrupt handler adds its
    frame and the 32 bytes the core stacks. With ``elf``, the library's functions (libgcc, newlib) and the
    calls the compiler emits itself come from the image's disassembly (image_functions): their frames count.
    Returns (bytes, the path).
    """
    frames: dict[str, int] = {}
    edges: dict[str, set[str]] = {}
    skip = unlinked(build_dir)
    for ci in build_dir.glob("*.ci"):
        if ci.stem in skip:
            continue
        text = ci.read_text()
        node = r'node: \{ title: "([^"]+)" label: "[^\\"]*\\n([^\\"]+)\\n(\d+) bytes'
        for title, _where, size in re.findall(node, text):
            frames[title] = int(size)
        for src, dst in re.findall(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"', text):
            edges.setdefault(src, set()).add(dst)
    hal = {f for f in frames if f.rsplit(":", 1)[-1] in callbacks}
    image = image_functions(elf) if elf else {}
    by_name: dict[str, set[str]] = {}
    for title in frames:
        by_name.setdefault(title.rsplit(":", 1)[-1], set()).add(title)
    for title in list(frames):  # what the disassembly calls and the call graph does not show (libcalls)
        for callee in image.get(title.rsplit(":", 1)[-1], (0, set(), False))[1]:
            edges.setdefault(title, set()).update(by_name.get(callee, {callee}))
    indirect: dict[str, set[str]] = {}
    for caller, symbol in (tables or {}).items():
        assert elf is not None
        indirect[caller] = {t for f in table_targets(elf, symbol) for t in by_name.get(f, {f})}

    def library(fn: str, path: tuple[str, ...]) -> tuple[int, list[str]]:
        frame, callees, through_register = image[fn]
        if frame is None or through_register:
            raise RuntimeError(f"{fn}: a library function whose stack cannot be bounded statically")
        best: tuple[int, list[str]] = (0, [])
        for callee in callees - set(path):
            if callee in image:
                best = max(best, library(callee, (*path, callee)), key=lambda b: b[0])
        return frame + best[0], [fn, *best[1]]

    def deepest(fn: str, path: tuple[str, ...]) -> tuple[int, list[str]]:
        if fn not in frames and fn not in edges:
            return library(fn, path) if fn in image else (0, [fn])
        callees = edges.get(fn, set())
        if "__indirect_call" in callees:
            if fn.endswith("kmz_receiver_feed"):
                targets = {f for f in frames if f.endswith(":on_block")}
            else:
                targets = hal | indirect.get(fn.rsplit(":", 1)[-1], set())
            callees = (callees - {"__indirect_call"}) | targets
        best: tuple[int, list[str]] = (0, [])
        for callee in callees:
            if callee in path or (callee not in frames and callee not in edges and callee not in image):
                continue  # recursion, or (without elf) a library function without a frame record
            best = max(best, deepest(callee, (*path, callee)), key=lambda b: b[0])
        return frames.get(fn, 0) + best[0], [fn, *best[1]]

    total, path = deepest(root, (root,))
    if handlers:
        isr = max((deepest(h, (h,)) for h in handlers), key=lambda b: b[0])
        total += isr[0] + 32
        path += ["<interrupt>", *isr[1]]
    return total, path
