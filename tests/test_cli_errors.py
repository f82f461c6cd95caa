"""The errors a newcomer meets first are one line on stderr, exit 2, no traceback.

Each test runs the real command in a subprocess, as a user would, and checks that
nothing started (no "ready" line) and that the one line says what to change.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from rolle import ports

TIMEOUT_S = 120.0  # a loaded machine imports cv2 and onnxruntime slowly


def rolle(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rolle", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        stdin=subprocess.DEVNULL,
    )


def one_line_error(done: subprocess.CompletedProcess) -> str:
    """The error line, after checking the exit code and that it is the only line."""
    assert "Traceback" not in done.stderr, done.stderr
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    assert "ready" not in done.stdout
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith("rolle serve: error: "), lines[0]
    return lines[0]


@pytest.fixture
def listening():
    """A port this test process listens on, as another program would hold it."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


def test_port_in_use_names_the_option_and_the_program_that_holds_it(tmp_path, listening):
    done = rolle(
        "serve",
        "--host",
        "127.0.0.1",
        "--port",
        str(listening),
        "--data-dir",
        str(tmp_path / "data"),
        "--log-level",
        "warning",
        cwd=tmp_path,
    )
    line = one_line_error(done)
    assert f"port {listening} is in use" in line
    assert "--port" in line
    assert f"pid {os.getpid()} (" in line  # this test process holds it


def test_port_holder_is_found_in_the_socket_tables(listening):
    assert ports.holder(listening).startswith(f"pid {os.getpid()} (")


def test_port_holder_of_a_free_port_is_unknown():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    free = s.getsockname()[1]
    s.close()
    assert ports.holder(free) is None


def test_port_holder_without_access_to_the_process_names_its_user(tmp_path):
    # A /proc where the socket table lists the port but no process's fds can be read,
    # as for another user's process without root.
    (tmp_path / "net").mkdir()
    header = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode\n"
    row = "   0: 00000000:1F90 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 4242 1\n"
    (tmp_path / "net" / "tcp").write_text(header + row)
    (tmp_path / "net" / "tcp6").write_text(header)
    (tmp_path / "1234").mkdir()  # no fd/ folder: unreadable
    assert ports.holder(8080, proc=tmp_path) == "a program of user root"
    assert ports.holder(8081, proc=tmp_path) is None


def test_missing_config_file_is_one_line(tmp_path):
    line = one_line_error(rolle("serve", "--config", str(tmp_path / "nosuch.toml"), cwd=tmp_path))
    assert "nosuch.toml does not exist" in line


def test_malformed_config_file_names_the_file_and_the_line(tmp_path):
    bad = tmp_path / "rolle.toml"
    bad.write_text("[server]\nport = 8080\n[camera\nfps = 32\n")
    line = one_line_error(rolle("serve", "--config", str(bad), cwd=tmp_path))
    assert "rolle.toml is not valid TOML" in line and "line 3" in line


def test_config_with_a_wrong_value_names_the_key(tmp_path):
    bad = tmp_path / "rolle.toml"
    bad.write_text('[server]\nport = "eighty"\n')
    line = one_line_error(rolle("serve", "--config", str(bad), cwd=tmp_path))
    assert "server.port" in line


def test_data_dir_that_cannot_be_created_stops_before_the_hardware(tmp_path):
    # A config for the real car: had the hardware been opened first, the error would be
    # the missing I2C bus (this machine has none), not the data dir.
    (tmp_path / "a-file").write_text("not a folder")
    car = tmp_path / "car.toml"
    car.write_text('[hw]\nbackend = "pi"\ni2c_bus = 99\n[camera]\nsource = "picamera2"\n')
    data = tmp_path / "a-file" / "data"
    line = one_line_error(
        rolle("serve", "--config", str(car), "--data-dir", str(data), "--port", "0", cwd=tmp_path)
    )
    assert f"the data dir {data} is not writable" in line
    assert "--data-dir" in line


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder")
def test_read_only_data_dir_is_one_line(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    data.chmod(0o500)
    try:
        line = one_line_error(rolle("serve", "--data-dir", str(data), "--port", "0", cwd=tmp_path))
    finally:
        data.chmod(0o700)
    assert "not writable" in line and "Permission denied" in line


def test_unknown_track_lists_the_shipped_tracks(tmp_path):
    line = one_line_error(
        rolle(
            "serve",
            "--track",
            "nosuch",
            "--data-dir",
            str(tmp_path / "data"),
            "--port",
            "0",
            cwd=tmp_path,
        )  # fmt: skip
    )
    assert "nosuch" in line
    assert "paper" in line and "oval" in line  # the shipped tracks are named


def test_log_level_sets_what_the_daemon_logs(tmp_path, listening):
    args = ["serve", "--host", "127.0.0.1", "--port", str(listening)]
    args += ["--data-dir", str(tmp_path / "data")]
    debug = rolle(*args, "--log-level", "DEBUG", cwd=tmp_path)
    assert debug.returncode == 2 and " DEBUG " in debug.stderr  # asyncio's selector line
    assert debug.stderr.strip().splitlines()[-1].startswith("rolle serve: error: port")
    quiet = rolle(*args, "--log-level", "error", cwd=tmp_path)
    assert " DEBUG " not in quiet.stderr and " INFO " not in quiet.stderr


async def test_server_that_cannot_bind_raises_a_user_error_carrying_the_cause(daemon):
    # The port was free when serve_command checked it but taken by the time the server
    # binds (here: by the running daemon itself): still one line, with the OS's reason.
    from rolle import server
    from rolle.errors import UserError

    with pytest.raises(UserError) as err:
        app = server.make_app(daemon.car, daemon.token)
        await server.serve(app, "127.0.0.1", daemon.daemon.port)
    assert f"cannot listen on 127.0.0.1:{daemon.daemon.port}" in str(err.value)
    assert isinstance(err.value.__cause__, OSError)
    line = ports.listen_error(err.value.__cause__, "127.0.0.1", daemon.daemon.port)
    assert f"port {daemon.daemon.port} is in use by pid {os.getpid()} (" in line


def test_wrong_host_names_the_option(tmp_path):
    done = rolle(
        "serve", "--host", "192.0.2.1", "--port", "8080", "--data-dir", str(tmp_path), cwd=tmp_path
    )
    line = one_line_error(done)
    assert "192.0.2.1" in line and "--host" in line
