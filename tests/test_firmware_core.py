"""The firmware's plain-C core, compiled with the host's gcc.

Two ways in: the C unit tests in firmware/tests/ (each one a pytest test here),
and the core loaded with ctypes so the C and Python ends of the protocol are
checked against each other, line by line.
"""

from __future__ import annotations

import ctypes
import random
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from rolle.pilot.protocol import Reading, Status, crc16, format_reading, format_status, parse_line

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware"
CORE_C = FIRMWARE / "RollE_Pilot" / "pilot_core.c"
TESTS_C = FIRMWARE / "tests" / "test_pilot_core.c"
CC = shutil.which("gcc") or shutil.which("cc")

pytestmark = pytest.mark.skipif(
    CC is None, reason="no host C compiler (gcc) on PATH (apt-get install gcc)"
)

C_TESTS = re.findall(r"^\s*RUN\((\w+)\);", TESTS_C.read_text(), re.M)


def compile_c(out: Path, *args: str) -> Path:
    cmd = [CC, "-std=c99", "-O1", "-Wall", "-Wextra", "-Werror", f"-I{CORE_C.parent}", *args]
    result = subprocess.run([*cmd, "-o", str(out)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture(scope="module")
def c_test_output(tmp_path_factory) -> str:
    exe = compile_c(tmp_path_factory.mktemp("core") / "test_pilot_core", str(TESTS_C), str(CORE_C))
    result = subprocess.run([str(exe)], capture_output=True, text=True, timeout=30)
    return result.stdout


@pytest.mark.parametrize("name", C_TESTS)
def test_c_unit_test(c_test_output, name):
    failures = [line for line in c_test_output.splitlines() if line.startswith(f"FAIL {name}:")]
    assert not failures, "\n".join(failures)
    assert f"ok {name}" in c_test_output.splitlines()


def test_every_c_test_ran(c_test_output):
    assert len(C_TESTS) >= 15
    assert c_test_output.rstrip().endswith("0 failed")


# ---- the core through ctypes ----


class Axis(ctypes.Structure):
    _fields_ = [
        ("center", ctypes.c_uint16),
        ("deadband", ctypes.c_uint16),
        ("invert", ctypes.c_bool),
    ]


class CReading(ctypes.Structure):
    _fields_ = [
        ("seq", ctypes.c_uint8),
        ("steering", ctypes.c_int16),
        ("throttle", ctypes.c_int16),
        ("buttons", ctypes.c_uint8),
        ("faults", ctypes.c_uint8),
        ("taps", ctypes.c_uint8),
        ("laps", ctypes.c_uint8),
        ("modes", ctypes.c_uint8),
    ]


class CStatus(ctypes.Structure):
    _fields_ = [
        ("link", ctypes.c_bool),
        ("mode", ctypes.c_char),
        ("recording", ctypes.c_bool),
        ("takeover", ctypes.c_bool),
        ("latched", ctypes.c_bool),
        ("autonomy", ctypes.c_int8),
        ("message", ctypes.c_char * 21),
    ]


@pytest.fixture(scope="module")
def core(tmp_path_factory):
    lib = ctypes.CDLL(
        str(
            compile_c(
                tmp_path_factory.mktemp("lib") / "pilot_core.so", "-shared", "-fPIC", str(CORE_C)
            )
        )
    )
    lib.pilot_crc16.restype = ctypes.c_uint16
    lib.pilot_crc16.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
    lib.pilot_axis_calibrate.restype = ctypes.c_bool
    lib.pilot_axis_calibrate.argtypes = [
        ctypes.POINTER(Axis),
        ctypes.c_uint16,
        ctypes.c_uint16,
        ctypes.c_bool,
    ]
    lib.pilot_axis_map.restype = ctypes.c_int16
    lib.pilot_axis_map.argtypes = [ctypes.POINTER(Axis), ctypes.c_uint16]
    lib.pilot_format_reading.restype = ctypes.c_size_t
    lib.pilot_format_reading.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.POINTER(CReading)]
    lib.pilot_parse_status.restype = ctypes.c_int
    lib.pilot_parse_status.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.POINTER(CStatus)]
    return lib


def axis(core, center=512, deadband=0, invert=False) -> Axis:
    a = Axis()
    assert core.pilot_axis_calibrate(ctypes.byref(a), center, deadband, invert)
    return a


def test_stick_at_0_512_1023_maps_to_full_left_centre_full_right(core):
    a = axis(core)
    assert [core.pilot_axis_map(ctypes.byref(a), raw) for raw in (0, 512, 1023)] == [-1000, 0, 1000]


def test_deadband_holds_a_wobbly_centre_at_exactly_zero(core):
    a = axis(core, deadband=24)
    assert {core.pilot_axis_map(ctypes.byref(a), raw) for raw in range(488, 537)} == {0}
    assert core.pilot_axis_map(ctypes.byref(a), 537) > 0
    assert core.pilot_axis_map(ctypes.byref(a), 487) < 0


def test_c_and_python_checksums_agree(core):
    rng = random.Random(7)
    for _ in range(200):
        data = bytes(rng.randrange(0x20, 0x7F) for _ in range(rng.randrange(0, 60)))
        assert core.pilot_crc16(data, len(data)) == crc16(data)
    assert core.pilot_crc16(b"123456789", 9) == 0x29B1


def test_v2_readings_the_firmware_formats_parse_in_python(core):
    buf = ctypes.create_string_buffer(80)
    rng = random.Random(3)
    cases = [
        (0, 0, 0, 0, 0, 0, 0, 0),
        (255, -1000, 1000, 7, 0, 255, 255, 255),
        (17, 1, -1, 4, 2, 9, 1, 3),
    ]
    for _ in range(100):
        axes = (rng.randint(-1000, 1000), rng.randint(-1000, 1000))
        presses = (rng.randrange(256), rng.randrange(256), rng.randrange(256))
        cases.append((rng.randrange(256), *axes, rng.randrange(8), rng.randrange(4), *presses))
    for seq, steering, throttle, buttons, faults, taps, laps, modes in cases:
        r = CReading(seq, steering, throttle, buttons, faults, taps, laps, modes)
        n = core.pilot_format_reading(buf, len(buf), ctypes.byref(r))
        assert n > 0
        line = buf.raw[:n]
        assert line.startswith(b"RP2,") and line.count(b",") == 8  # nine fields
        assert parse_line(line) == Reading(
            seq, steering / 1000, throttle / 1000, buttons, faults, taps, laps, modes
        )
        assert format_reading(parse_line(line)) == line  # byte for byte, both ways


def test_the_firmwares_line_without_its_ninth_field_is_the_eight_field_v2_line(core):
    # firmware 2.0 sent the same fields without `modes`: what it sent, Python still reads,
    # and writes back byte for byte
    buf = ctypes.create_string_buffer(80)
    r = CReading(42, -250, 500, 1, 0, 3, 1, 6)
    n = core.pilot_format_reading(buf, len(buf), ctypes.byref(r))
    body = buf.raw[:n].split(b"*")[0]
    assert body == b"RP2,42,-250,500,1,0,3,1,6"
    old = body.rsplit(b",", 1)[0]
    line = old + b"*%04X\n" % crc16(old)
    parsed = parse_line(line)
    assert parsed == Reading(42, -0.25, 0.5, 1, 0, 3, 1, modes=None)
    assert format_reading(parsed) == line


@pytest.mark.parametrize(
    "status, mode_code, autonomy",
    [
        (Status(True, "manual", False, ""), b"M", -1),
        (Status(True, "autonomous", True, "Centre throttle", autonomy=97.4), b"A", 97),
        (Status(True, "autonomous", False, takeover=True, autonomy=100.0), b"A", 100),
        (Status(True, "manual", False, latched=True, autonomy=0.0), b"M", 0),
        (Status(False, None, False, "No car link"), b"-", -1),
    ],
)
def test_v2_status_lines_python_formats_parse_in_the_firmware(core, status, mode_code, autonomy):
    line = format_status(status).rstrip(b"\n")
    out = CStatus()
    assert core.pilot_parse_status(line, len(line), ctypes.byref(out)) == 0
    assert (out.link, out.mode, out.recording) == (status.link, mode_code, status.recording)
    assert (out.takeover, out.latched, out.autonomy) == (status.takeover, status.latched, autonomy)
    assert out.message.decode() == status.message


def test_firmware_rejects_a_status_line_with_a_bad_checksum_or_version(core):
    out = CStatus()
    good = format_status(Status(True, "manual", False, "")).rstrip(b"\n")
    flipped = good.replace(b"RS2,1", b"RS2,0")
    assert core.pilot_parse_status(flipped, len(flipped), ctypes.byref(out)) == 2
    v1 = format_status(Status(True, "manual", False, ""), version=1).rstrip(b"\n")
    assert core.pilot_parse_status(v1, len(v1), ctypes.byref(out)) == 3  # an old rolle
    body = b"RS3,1,M,0,0,0,-,"
    v3 = body + b"*%04X" % crc16(body)
    assert core.pilot_parse_status(v3, len(v3), ctypes.byref(out)) == 3
