"""`rolle install-service`: the systemd unit that starts the car's daemon at boot."""

from __future__ import annotations

import pwd
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from rolle import service
from rolle.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "rolle-pi.toml"


def args(config=EXAMPLE, user="root", unit_dir=None, print_=False):
    return SimpleNamespace(config=str(config), user=user, unit_dir=str(unit_dir), print=print_)


def unit_keys(text: str) -> dict[str, list[str]]:
    """`Key=value` lines by key (systemd allows repeats), comments and headers left out."""
    keys: dict[str, list[str]] = {}
    for line in text.splitlines():
        if "=" in line and not line.startswith(("#", "[")):
            k, v = line.split("=", 1)
            keys.setdefault(k, []).append(v)
    return keys


def test_unit_restarts_on_failure_and_runs_this_venvs_rolle_with_the_config(tmp_path, capsys):
    assert service.install_service_command(args(print_=True)) == 0
    keys = unit_keys(capsys.readouterr().out)
    exec_start = keys["ExecStart"][0].split()
    venv_bin = Path(sys.executable).parent
    assert exec_start[0] in (str(venv_bin / "rolle"), sys.executable)
    assert exec_start[-3:] == ["serve", "--config", str(EXAMPLE.absolute())]
    assert keys["Restart"] == ["on-failure"]
    assert keys["After"] == ["network-online.target"]
    assert keys["Wants"] == ["network-online.target"]
    assert keys["User"] == ["root"]
    assert keys["KillSignal"] == ["SIGTERM"]
    assert int(keys["TimeoutStopSec"][0]) >= 5
    assert keys["WantedBy"] == ["multi-user.target"]


def test_unit_stops_the_car_after_the_daemon_ends_for_any_reason(capsys):
    assert service.install_service_command(args(print_=True)) == 0
    keys = unit_keys(capsys.readouterr().out)
    start, stop = keys["ExecStart"][0].split(), keys["ExecStopPost"][0].split()
    # The same rolle, the same config: `rolle neutral` runs after a stop, a crash, SIGKILL,
    # the OOM killer or the watchdog.
    assert stop[0] == start[0]
    assert stop[-3:] == ["neutral", "--config", str(EXAMPLE.absolute())]


def test_unit_is_watched_by_systemd_and_has_file_handles_to_spare(capsys):
    assert service.install_service_command(args(print_=True)) == 0
    keys = unit_keys(capsys.readouterr().out)
    assert keys["Type"] == ["notify"]
    assert keys["NotifyAccess"] == ["main"]
    assert 1 <= float(keys["WatchdogSec"][0]) <= 10
    assert int(keys["LimitNOFILE"][0]) >= 4096


def test_install_writes_the_unit_and_says_how_to_enable_it(tmp_path, capsys):
    assert service.install_service_command(args(unit_dir=tmp_path)) == 0
    unit = tmp_path / "rolle.service"
    assert unit.stat().st_mode & 0o777 == 0o644
    assert "Restart=on-failure" in unit.read_text()
    out = capsys.readouterr().out
    assert "sudo systemctl daemon-reload && sudo systemctl enable --now rolle" in out
    assert "journalctl -u rolle" in out


def test_unit_for_a_relative_config_names_it_absolutely(tmp_path, capsys, monkeypatch):
    (tmp_path / "car.toml").write_text(EXAMPLE.read_text())
    monkeypatch.chdir(tmp_path)
    service.install_service_command(args(config="car.toml", print_=True))
    keys = unit_keys(capsys.readouterr().out)
    assert keys["ExecStart"][0].endswith(f"--config {tmp_path / 'car.toml'}")
    assert keys["WorkingDirectory"] == [str(tmp_path)]


def test_paths_with_spaces_and_percent_are_quoted_for_systemd():
    unit = service.render_unit("/home/pi/my car/100%.toml", "pi", command=["/opt/rolle/bin/rolle"])
    (line,) = [x for x in unit.splitlines() if x.startswith("ExecStart=")]
    assert line == 'ExecStart=/opt/rolle/bin/rolle serve --config "/home/pi/my car/100%%.toml"'
    (line,) = [x for x in unit.splitlines() if x.startswith("ExecStopPost=")]
    assert line == 'ExecStopPost=/opt/rolle/bin/rolle neutral --config "/home/pi/my car/100%%.toml"'


def test_broken_config_gets_no_unit(tmp_path):
    bad = tmp_path / "rolle.toml"
    bad.write_text("[hw]\nbackend = 'pie'\n")
    with pytest.raises(UserError, match="hw.backend"):
        service.install_service_command(args(config=bad, unit_dir=tmp_path))
    assert not (tmp_path / "rolle.service").exists()


def test_daemon_is_not_installed_as_root_by_accident(monkeypatch, tmp_path):
    monkeypatch.delenv("SUDO_USER", raising=False)
    monkeypatch.setattr(service.getpass, "getuser", lambda: "root")
    with pytest.raises(UserError, match="--user"):
        service.install_service_command(args(user=None, unit_dir=tmp_path))


def test_under_sudo_the_unit_runs_as_the_invoking_user(monkeypatch, capsys):
    someone = next((p.pw_name for p in pwd.getpwall() if p.pw_uid != 0), None)
    if someone is None:
        pytest.skip("no unprivileged user on this machine")
    monkeypatch.setenv("SUDO_USER", someone)
    service.install_service_command(args(user=None, print_=True))
    assert unit_keys(capsys.readouterr().out)["User"] == [someone]


def test_unknown_user_is_an_error():
    with pytest.raises(UserError, match="does not exist"):
        service.install_service_command(args(user="no-such-user-xyz", print_=True))


def test_unwritable_unit_dir_says_to_use_sudo(tmp_path, monkeypatch):
    def denied(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "write_text", denied)
    with pytest.raises(UserError, match="sudo"):
        service.install_service_command(args(unit_dir=tmp_path / "system"))


def test_shipped_example_unit_is_what_install_service_writes():
    expected = service.render_unit(
        "/home/pi/rolle.toml",
        "pi",
        command=["/home/pi/rolle-venv/bin/rolle"],
        groups=("i2c", "video", "gpio"),
        workdir="/home/pi",
    )
    assert (ROOT / "deploy" / "rolle.service").read_text() == expected


verify = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze missing (apt-get install systemd)",
)


def _verify(unit: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60
    )


@verify
def test_installed_unit_passes_systemd_analyze_verify(tmp_path):
    service.install_service_command(args(unit_dir=tmp_path))
    result = _verify(tmp_path / "rolle.service")
    assert result.returncode == 0, result.stderr
    assert "rolle.service" not in result.stderr


@verify
def test_systemd_analyze_verify_does_catch_a_broken_unit(tmp_path):
    """The check above means something: verify rejects a unit whose command is not there."""
    unit = tmp_path / "rolle.service"
    text = service.render_unit(EXAMPLE, "root", command=["/nonexistent/bin/rolle"])
    unit.write_text(text)
    result = _verify(unit)
    assert result.returncode != 0
    assert "/nonexistent/bin/rolle" in result.stderr
