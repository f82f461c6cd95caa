"""`rolle install-service`: the systemd unit that starts the daemon at boot with the car's config.

The unit runs the daemon from the same virtual environment as this command
(`sys.executable`), as an unprivileged user, and restarts it when it fails: the
daemon exits non-zero after stopping the car on a lost I2C bus, and systemd
brings it back, which re-arms the ESC with neutral. Whatever ends the daemon, even
SIGKILL or the OOM killer, `rolle neutral` runs after it (`ExecStopPost`); a frozen
event loop stops the watchdog pings (`Type=notify`, `WatchdogSec`) and is killed.

It is sandboxed (`systemd-analyze security` rates it about 2 OK; tests/test_service_sandbox.py
checks the bound): the OS read-only, the home folders read-only but for the config's
folder and the data folder, no privileges, only the I2C, camera and USB-serial devices,
and a system-call filter.
"""

from __future__ import annotations

import argparse
import getpass
import grp
import os
import pwd
import sys
from pathlib import Path

from rolle import config as config_mod
from rolle.errors import UserError

UNIT_NAME = "rolle.service"

# Groups that own /dev/i2c-* and the camera devices on Raspberry Pi OS.
HARDWARE_GROUPS = ("i2c", "video", "gpio")

UNIT_TEMPLATE = """\
# RollE daemon: written by `rolle install-service`; rerun it rather than editing by hand.
[Unit]
Description=RollE self-driving car daemon
Wants=network-online.target
After=network-online.target
# Five failed starts within a minute (a config error, a missing camera) and systemd gives up.
StartLimitIntervalSec=60
StartLimitBurst=5

[Service]
# The daemon says READY=1 once it serves, then pings the watchdog from its event loop:
# a loop frozen for WatchdogSec is killed (and the car stopped by ExecStopPost below).
Type=notify
NotifyAccess=main
WatchdogSec={watchdog_s}
User={user}
{groups}WorkingDirectory={workdir}
Environment=PYTHONUNBUFFERED=1
ExecStart={exec_start}
# Runs after the daemon ends for any reason (a stop, a crash, SIGKILL, the OOM killer, the
# watchdog): a PCA9685 keeps its last pulse when the daemon dies, so this writes neutral.
ExecStopPost={exec_stop_post}
Restart=on-failure
RestartSec=2
# SIGTERM makes the daemon write neutral pulses and close the recording before it exits.
KillSignal=SIGTERM
TimeoutStopSec=10
# systemd's default of 1024 open files is too few for a car under a connection flood.
LimitNOFILE={nofile}
# The control loop's thread may take SCHED_FIFO priority 1, and no higher (rolle/realtime.py):
# a drive then reaches the PCA9685 as soon as it arrives, whatever else keeps the cores busy.
LimitRTPRIO=1

# The sandbox (systemd-analyze security rolle.service). The daemon serves the network and
# loads models from it: if it is ever subverted, it can reach only what a car needs.
# The OS is read-only; of the home folders, only where Save writes the config and where
# the runs and models go are writable.
ProtectSystem=strict
ProtectHome=read-only
ReadWritePaths={writable}
PrivateTmp=yes
UMask=0027
# No privileges to gain or keep: the daemon needs none.
NoNewPrivileges=yes
CapabilityBoundingSet=
RestrictSUIDSGID=yes
LockPersonality=yes
# Real-time scheduling stays allowed for the one priority LimitRTPRIO grants (see above).
RestrictRealtime=no
RestrictNamespaces=yes
# Devices: the PCA9685's I2C bus, the cameras (V4L2, libcamera's media nodes and DMA heaps,
# the Pi's VideoCore), a Pilot on USB serial; nothing else but /dev/null and the like.
DevicePolicy=closed
DeviceAllow=char-i2c rw
DeviceAllow=char-video4linux rw
DeviceAllow=char-media rw
DeviceAllow=char-dma_heap rw
DeviceAllow=char-vchiq rw
DeviceAllow=char-vcsm-cma rw
DeviceAllow=char-ttyACM rw
DeviceAllow=char-ttyUSB rw
ProtectClock=yes
ProtectHostname=yes
ProtectKernelTunables=yes
ProtectKernelModules=yes
ProtectKernelLogs=yes
ProtectControlGroups=yes
ProtectProc=invisible
# The web page and MQTT (IPv4, IPv6), sd_notify and the journal (UNIX), udev (netlink).
RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_NETLINK
SystemCallArchitectures=native
SystemCallFilter=@system-service
SystemCallFilter=~@privileged
SystemCallErrorNumber=EPERM

[Install]
WantedBy=multi-user.target
"""
WATCHDOG_S = 3  # pings every 1.5 s; a car on a frozen loop is stopped within about 3 s
NOFILE = 4096


def _quote(arg: str) -> str:
    """One ExecStart word: systemd splits on spaces and expands % specifiers."""
    arg = arg.replace("%", "%%")
    if any(c in arg for c in " \t\"'\\;$"):
        return '"' + arg.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return arg


def rolle_command(executable: str | None = None) -> list[str]:
    """How to start this installation's `rolle`: the venv's script, else `python -m rolle`."""
    python = Path(executable or sys.executable)
    script = python.parent / "rolle"
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [str(python), "-m", "rolle"]


def render_unit(
    config_path: str | os.PathLike,
    user: str,
    *,
    command: list[str] | None = None,
    groups: tuple[str, ...] = (),
    workdir: str | None = None,
    data_dir: str | os.PathLike | None = None,
) -> str:
    """The unit. `data_dir` (default: the user's ~/.local/share/rolle) and the config's
    folder are the only writable places outside /tmp."""
    rolle = command or rolle_command()
    serve = [*rolle, "serve", "--config", str(config_path)]
    neutral = [*rolle, "neutral", "--config", str(config_path)]
    if data_dir is None:
        data_dir = Path(_home(user)) / ".local" / "share" / "rolle"
    return UNIT_TEMPLATE.format(
        user=user,
        groups=f"SupplementaryGroups={' '.join(groups)}\n" if groups else "",
        workdir=_quote(workdir or str(Path(config_path).parent)),
        exec_start=" ".join(_quote(a) for a in serve),
        exec_stop_post=" ".join(_quote(a) for a in neutral),
        writable=" ".join(_quote(str(d)) for d in writable_dirs(config_path, data_dir)),
        watchdog_s=WATCHDOG_S,
        nofile=NOFILE,
    )


def writable_dirs(config_path: str | os.PathLike, data_dir: str | os.PathLike) -> list[Path]:
    """The config's folder (Save replaces the file through a temporary one beside it, and
    keeps a .bak) and the data folder, leaving out one that lies inside the other."""
    dirs = [Path(config_path).parent, Path(data_dir)]
    kept = [d for d in dirs if not any(o != d and d.is_relative_to(o) for o in dirs)]
    return list(dict.fromkeys(kept))


def _home(user: str) -> str:
    try:
        return pwd.getpwnam(user).pw_dir
    except KeyError:
        return f"/home/{user}"


def data_dir_for(cfg: config_mod.Config, user: str) -> Path:
    """Where the daemon, run as `user`, keeps its runs and models (`~` is that user's)."""
    if cfg.record.data_dir:
        path = cfg.record.data_dir
        if path == "~" or path.startswith("~/"):
            path = _home(user) + path[1:]
        return Path(path).absolute()
    return Path(_home(user)) / ".local" / "share" / "rolle"


def make_data_dir(path: Path, user: str) -> None:
    """The data folder must exist before the unit starts: systemd mounts it writable, and
    the daemon could not create it in a read-only home. Made for `user` when run as root."""
    missing = [p for p in (path, *path.parents) if not p.exists()]
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() == 0 and missing:
        entry = pwd.getpwnam(user)
        for made in missing:
            os.chown(made, entry.pw_uid, entry.pw_gid)


def _invoking_user() -> str:
    # Under sudo, the unit is for the person who typed the command, not for root.
    return os.environ.get("SUDO_USER") or getpass.getuser()


def _existing_groups(names: tuple[str, ...]) -> tuple[str, ...]:
    found = []
    for name in names:
        try:
            grp.getgrnam(name)
        except KeyError:
            continue
        found.append(name)
    return tuple(found)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        metavar="FILE",
        required=True,
        help="the car's config the service starts `rolle serve` with (checked first)",
    )
    p.add_argument(
        "--user",
        help="the login the daemon runs as (default: the user who ran sudo, else you)",
    )
    p.add_argument(
        "--unit-dir",
        metavar="DIR",
        default="/etc/systemd/system",
        help="where rolle.service is written",
    )
    p.add_argument("--print", action="store_true", help="print the unit instead of installing it")


def install_service_command(args) -> int:
    config_path = Path(args.config).expanduser().absolute()
    cfg = config_mod.load(config_path)  # a unit for a broken config would only crash-loop
    user = args.user or _invoking_user()
    try:
        pwd.getpwnam(user)
    except KeyError:
        raise UserError(f"user {user!r} does not exist: pass --user with the car's login") from None
    if user == "root" and not args.user:
        raise UserError(
            "refusing to run the car's daemon as root: run this with sudo from your own login, "
            "or pass --user NAME"
        )
    data_dir = data_dir_for(cfg, user)
    unit = render_unit(
        config_path, user, groups=_existing_groups(HARDWARE_GROUPS), data_dir=data_dir
    )
    if args.print:
        sys.stdout.write(unit)
        return 0
    target = Path(args.unit_dir) / UNIT_NAME
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{UNIT_NAME}.tmp")
        tmp.write_text(unit, encoding="utf-8")
        tmp.chmod(0o644)
        tmp.replace(target)
    except PermissionError:
        raise UserError(
            f"no permission to write {target}: run it with sudo, e.g. "
            f"sudo {' '.join(rolle_command())} install-service --config {config_path}"
        ) from None
    except OSError as exc:
        raise UserError(f"cannot write {target}: {exc.strerror or exc}") from None
    try:
        make_data_dir(data_dir, user)
    except OSError as exc:
        raise UserError(f"cannot make the data folder {data_dir}: {exc.strerror or exc}") from None
    print(f"wrote {target} (runs as {user}, config {config_path})")
    print(
        f"sandboxed: it may write only {' and '.join(map(str, writable_dirs(config_path, data_dir)))}"
    )
    if cfg.hw.backend != "pi":
        print('note: this config has hw.backend = "sim": the service will run the simulator')
    print("start it now and at every boot:")
    print("  sudo systemctl daemon-reload && sudo systemctl enable --now rolle")
    print("its log, with the page URL and token:  journalctl -u rolle -f")
    return 0
