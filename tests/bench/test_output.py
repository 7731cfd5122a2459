"""The one output writer (bench/common/output.py): regular files only, atomic, umask, symlinks followed."""

from __future__ import annotations

import os
import socket
import stat

import pytest

from bench.common.output import (
    EXIT_BAD_PATH,
    EXIT_IO,
    OutputError,
    PartialFile,
    check_output,
    check_output_dir,
    write_atomic,
)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_new_file_honours_the_umask(tmp_path) -> None:
    old = os.umask(0o022)
    try:
        write_atomic(tmp_path / "a.json", "{}\n")
        os.umask(0o002)
        write_atomic(tmp_path / "b.json", b"{}\n")
    finally:
        os.umask(old)
    assert _mode(tmp_path / "a.json") == 0o644
    assert _mode(tmp_path / "b.json") == 0o664
    assert (tmp_path / "b.json").read_bytes() == b"{}\n"


def test_a_replaced_file_keeps_its_mode_and_nothing_else_is_left(tmp_path) -> None:
    path = tmp_path / "cal.json"
    path.write_text("old\n")
    os.chmod(path, 0o640)
    write_atomic(path, "new\n")
    assert path.read_text() == "new\n"
    assert _mode(path) == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json"]


def test_a_symlink_stays_a_link_and_its_target_is_replaced(tmp_path) -> None:
    real_dir = tmp_path / "real"
    real_dir.mkdir()
    target = real_dir / "data.csv"
    target.write_text("old\n")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    write_atomic(link, "new\n")
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert target.read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.csv", "real"]


def test_a_dangling_symlink_gets_its_target_created(tmp_path) -> None:
    link = tmp_path / "link.csv"
    link.symlink_to(tmp_path / "missing.csv")
    write_atomic(link, "x\n")
    assert link.is_symlink() and (tmp_path / "missing.csv").read_text() == "x\n"


def test_refuses_a_fifo_a_socket_a_device_and_a_folder_touching_none(tmp_path) -> None:
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    sock_path = tmp_path / "sock"
    server = socket.socket(socket.AF_UNIX)
    server.bind(str(sock_path))
    try:
        for path, word in ((fifo, "FIFO"), (sock_path, "socket"), ("/dev/null", "device"), (tmp_path, "folder")):
            with pytest.raises(OutputError) as info:
                write_atomic(path, "x")
            assert info.value.exit_code == EXIT_BAD_PATH
            assert word in str(info.value) and "\n" not in str(info.value)
        assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and stat.S_ISSOCK(os.lstat(sock_path).st_mode)
        assert stat.S_ISCHR(os.lstat("/dev/null").st_mode)
    finally:
        server.close()
    link = tmp_path / "to-null"
    link.symlink_to("/dev/null")
    with pytest.raises(OutputError, match="leads to /dev/null"):
        check_output(link, "--out")
    assert link.is_symlink()


def test_missing_folder_is_exit_2_and_read_only_folder_exit_3(tmp_path) -> None:
    with pytest.raises(OutputError) as info:
        check_output(tmp_path / "nope" / "x.csv", "--csv")
    assert info.value.exit_code == EXIT_BAD_PATH and "does not exist" in str(info.value)
    if os.geteuid() == 0:
        return  # root writes anywhere: the permission half needs an unprivileged user
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o555)
    try:
        with pytest.raises(OutputError) as info:
            check_output(ro / "x.csv", "--csv")
        assert info.value.exit_code == EXIT_IO and "permission denied" in str(info.value)
    finally:
        os.chmod(ro, 0o755)


def test_output_folder_checks(tmp_path) -> None:
    assert check_output_dir(tmp_path / "new", "--out") == tmp_path / "new"
    assert not (tmp_path / "new").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="not a folder"):
        check_output_dir(tmp_path / "file", "--out")
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "report.html").mkdir()
    with pytest.raises(OutputError, match="folder"):
        check_output_dir(tmp_path / "d", "--out", names=("report.html",))


def test_partial_file_grows_with_whole_lines_and_is_renamed_at_the_end(tmp_path) -> None:
    now = [0.0]
    target = tmp_path / "k.csv"
    target.write_text("the user's old file\n")
    out = PartialFile(target, "--csv", flush_every_s=1.0, now=lambda: now[0])
    out.write("a,b\n1,")
    assert out.partial.read_text() == ""  # nothing on disk before the first flush is due
    now[0] = 1.0
    out.write("2\n3,4")  # due: the whole lines go out, the part line waits
    assert out.partial.read_text() == "a,b\n1,2\n"
    assert target.read_text() == "the user's old file\n"
    out.write("\n")
    out.finish()
    assert target.read_text() == "a,b\n1,2\n3,4\n"
    assert not out.partial.exists()


def test_partial_file_abandoned_keeps_whole_lines(tmp_path) -> None:
    out = PartialFile(tmp_path / "k.csv", now=lambda: 0.0)
    out.write("h\n1\n2")
    assert out.abandon() == out.partial
    assert out.partial.read_text() == "h\n1\n"
    assert not (tmp_path / "k.csv").exists()


def test_a_command_writes_through_a_link_only_when_it_succeeds(tmp_path, capsys) -> None:
    from bench.cli import main
    from tests.bad_input_cases import capture_file
    target = tmp_path / "kept" / "cal.json"
    target.parent.mkdir()
    target.write_text("old\n")
    link = tmp_path / "cal.json"
    link.symlink_to(target)
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y\n1,abc\n")
    assert main(["fit", str(bad), "--out", str(link)]) == 2
    assert link.is_symlink() and target.read_text() == "old\n"
    assert main(["fit", str(capture_file(tmp_path)), "--out", str(link)]) == 0
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert '"model"' in target.read_text()
    assert sorted(p.name for p in target.parent.iterdir()) == ["cal.json"]
    capsys.readouterr()


def test_a_whole_write_removes_what_a_killed_writer_of_the_same_file_left(tmp_path) -> None:
    import time
    stale = tmp_path / ".cal.json.abc123.tmp"
    stale.write_text("half")
    old = time.time() - 3600
    os.utime(stale, (old, old))
    fresh = tmp_path / ".cal.json.def456.tmp"  # may belong to a writer still at work: kept
    fresh.write_text("in progress")
    other = tmp_path / ".other.json.abc123.tmp"
    other.write_text("x")
    os.utime(other, (old, old))
    write_atomic(tmp_path / "cal.json", "{}\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".cal.json.def456.tmp", ".other.json.abc123.tmp",
                                                          "cal.json"]
