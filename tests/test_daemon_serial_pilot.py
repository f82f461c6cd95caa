"""The Pilot plugged into the Pi: the daemon reads it directly, with the same failsafe."""

import asyncio
import contextlib

import pytest
from helpers import TICK, steer_us, throttle_us, wait_until
from test_pilot_session import FAST, FakePilot, Plug
from test_pilot_transmitter import pilot  # noqa: F401, F811  (the fixture: a RollE Pilot on a pty)

from rolle.config import PilotConfig
from rolle.hw.fakebus import pulse_us
from rolle.pilot.local import run_serial_pilot


async def test_pilot_on_the_pi_drives_and_unplugging_is_neutral(start_daemon, pilot):  # noqa: F811
    async with start_daemon(pilot={"serial": str(pilot.path)}) as d:
        pilot.steering, pilot.throttle = (
            -1.0,
            0.0,
        )  # sticks centred first: throttle is held at 0 until then
        await wait_until(lambda: abs(steer_us(d) - 1200) < TICK, timeout=5)
        pilot.throttle = 0.8
        await wait_until(lambda: throttle_us(d) > 1600, timeout=5)
        st = await d.status()
        assert st["pilot"] is True and st["steering"] == -1.0
        # a browser cannot take the wheel while the Pilot holds it
        ws = await d.ws()
        await ws.send_json({"type": "drive", "steering": 1.0, "throttle": 1.0})
        assert steer_us(d) == pytest.approx(1200, abs=TICK)
        pilot.unplug()
        await wait_until(lambda: abs(throttle_us(d) - 1500) < TICK, timeout=1.0)
        assert (await d.status())["pilot"] is False
        await ws.close()


# ---- local.py against the running car, through pyserial loop:// ports ----


@contextlib.asynccontextmanager
async def local_pilot(car, plug):
    task = asyncio.create_task(
        run_serial_pilot(PilotConfig(serial="/dev/ttyACM0"), car, opener=plug, **FAST)
    )
    try:
        yield
    finally:
        task.cancel()
        await asyncio.wait([task])


def throttle_pulse(d) -> float:
    return pulse_us(d.bus, d.cfg.throttle.channel)


async def test_no_serial_configured_means_no_local_pilot(daemon):
    await asyncio.wait_for(run_serial_pilot(PilotConfig(serial=""), daemon.car), 1.0)


async def test_local_pilot_drives_and_records_under_its_own_session(daemon):
    plug, fake = Plug(), FakePilot()
    async with local_pilot(daemon.car, plug):
        port = await plug.port()
        await fake.send(port, 2)
        await fake.send(port, 3, steering=0.5, throttle=0.3)
        await wait_until(lambda: daemon.car.snapshot()["throttle"] == 0.3)
        assert daemon.car.holder == "serial:/dev/ttyACM0"
        await fake.tap(port)
        await wait_until(lambda: daemon.car.snapshot()["recording"])
        await wait_until(lambda: any(s.recording for s in port.status_lines()))
        await fake.tap(port)  # the press that stops it
        await wait_until(lambda: not daemon.car.snapshot()["recording"])


async def test_unplugging_the_local_pilot_is_neutral_at_once_and_replug_resumes(daemon):
    plug, fake = Plug(), FakePilot()
    async with local_pilot(daemon.car, plug):
        port = await plug.port()
        await fake.send(port, 2)
        await fake.send(port, 5, steering=0.5, throttle=0.4)
        await wait_until(lambda: daemon.car.snapshot()["throttle"] == 0.4)
        assert throttle_pulse(daemon) > daemon.cfg.throttle.neutral_us + 50
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        plug.unplug()
        await wait_until(lambda: daemon.car.holder is None, timeout=1.0)
        assert loop.time() - t0 < 0.3  # at once, not after the 0.5 s command timeout
        assert throttle_pulse(daemon) == pytest.approx(daemon.cfg.throttle.neutral_us, abs=5.0)
        assert (await daemon.status())["throttle"] == 0.0
        plug.plugged = True
        port = await plug.port(2)
        await fake.send(port, 2)  # centred first: the Pilot re-arms only then
        await fake.send(port, 3, throttle=0.2)
        await wait_until(lambda: daemon.car.snapshot()["throttle"] == 0.2)


async def test_local_pilot_sending_garbage_is_released(daemon):
    plug, fake = Plug(), FakePilot()
    async with local_pilot(daemon.car, plug):
        port = await plug.port()
        await fake.send(port, 2)
        await fake.send(port, 2, throttle=0.5)
        await wait_until(lambda: daemon.car.snapshot()["throttle"] == 0.5)
        for _ in range(20):  # a loose wire: noise instead of lines
            port.pilot_writes(b"R\x13P1,0,0,5\xff00,0,0*12\n")
            await asyncio.sleep(0.02)
        await wait_until(lambda: daemon.car.holder is None, timeout=1.0)
        assert daemon.car.snapshot()["throttle"] == 0.0


async def test_local_pilot_shows_when_another_pilot_holds_control(daemon):
    ws = await daemon.ws()
    await ws.send_json({"type": "heartbeat"})
    await wait_until(lambda: daemon.car.holder is not None)
    page = daemon.car.holder
    plug, fake = Plug(), FakePilot()
    async with local_pilot(daemon.car, plug):
        port = await plug.port()
        for _ in range(6):
            await ws.send_json({"type": "drive", "steering": 0.0, "throttle": 0.0})
            await fake.send(port, 1, throttle=0.0)
            await asyncio.sleep(0.05)
        await wait_until(
            lambda: any(s.message == "Another pilot drives" for s in port.status_lines())
        )
    assert daemon.car.holder == page
    await ws.close()


async def test_a_long_press_on_the_local_pilot_marks_a_lap(daemon):
    plug, fake = Plug(), FakePilot()
    async with local_pilot(daemon.car, plug):
        port = await plug.port()
        await fake.send(port, 2)
        await fake.long_press(port)
        await wait_until(lambda: len(daemon.car.laps.marks) == 1)
        await fake.send(port, 2)
        await fake.long_press(port)
        await wait_until(lambda: len(daemon.car.laps.marks) == 2)
        assert daemon.car.laps.fields()["count"] == 1


async def test_the_local_pilot_takes_over_from_the_model_and_the_lcd_shows_autonomy(daemon):
    plug, fake = Plug(), FakePilot()
    async with local_pilot(daemon.car, plug):
        port = await plug.port()
        await fake.send(port, 3)
        await wait_until(lambda: daemon.car.holder == "serial:/dev/ttyACM0")
        adapter_session = daemon.car._sessions["serial:/dev/ttyACM0"]
        adapter_session.set_mode("autonomous")
        await fake.send(port, 10)
        assert (await daemon.status())["takeover"] is False
        await fake.send(port, 10, steering=-0.8)  # steering alone takes over
        await wait_until(lambda: daemon.car.snapshot()["takeover"])
        assert daemon.car.snapshot()["interventions"] == 1
        await fake.send(port, 10)  # sticks at centre: the model has the wheel again
        await wait_until(lambda: not daemon.car.snapshot()["takeover"])
        await wait_until(lambda: any(s.autonomy is not None for s in port.status_lines()))


# ---- the steering stick's switch: manual <-> autonomous, against the simulator car ----


async def test_a_stick_press_hands_the_car_to_the_model_the_sticks_take_over_and_a_second_hands_it_back(
    daemon,
):
    car = daemon.car
    assert car.snapshot()["model"]  # the simulator starts with the shipped model active
    plug, fake = Plug(), FakePilot()
    async with local_pilot(car, plug):
        port = await plug.port()
        await fake.send(port, 3)
        await wait_until(lambda: car.holder == "serial:/dev/ttyACM0")
        await fake.press_stick(port)
        await wait_until(lambda: car.snapshot()["mode"] == "autonomous")
        await wait_until(lambda: any(s.mode == "autonomous" for s in port.status_lines()))
        await fake.send(port, 10)  # centred: the model drives
        assert not car.snapshot()["takeover"] and car.snapshot()["interventions"] == 0
        await fake.send(port, 10, steering=-0.8)  # beyond the deadband: the sticks take over
        await wait_until(lambda: car.snapshot()["takeover"])
        assert car.snapshot()["interventions"] == 1
        await fake.send(port, 10)  # centred: the wheel goes back to the model
        await wait_until(lambda: not car.snapshot()["takeover"])
        assert car.snapshot()["mode"] == "autonomous"
        await fake.press_stick(port)
        await wait_until(lambda: car.snapshot()["mode"] == "manual")
        await wait_until(lambda: any(s.mode == "manual" for s in port.status_lines()[-3:]))
        assert car.holder == "serial:/dev/ttyACM0"
    last = car.snapshot()["last_session"]
    assert last is not None and last["interventions"] == 1


async def test_a_stick_press_without_a_model_leaves_the_car_manual_and_says_why(start_daemon):
    async with start_daemon(autopilot={"shipped_model": False}) as d:
        assert not d.car.snapshot()["model"]
        plug, fake = Plug(), FakePilot()
        async with local_pilot(d.car, plug):
            port = await plug.port()
            await fake.send(port, 3)
            await fake.press_stick(port)
            await wait_until(
                lambda: any(s.message == "No model loaded" for s in port.status_lines())
            )
            await fake.send(port, 3)
            assert d.car.snapshot()["mode"] == "manual"


async def test_a_stick_press_with_the_throttle_pushed_leaves_the_car_driving_manual(daemon):
    plug, fake = Plug(), FakePilot()
    async with local_pilot(daemon.car, plug):
        port = await plug.port()
        await fake.send(port, 3)
        await fake.press_stick(port, throttle=0.4)
        await wait_until(lambda: any(s.message == "Centre throttle" for s in port.status_lines()))
        await fake.send(port, 5)
        assert daemon.car.snapshot()["mode"] == "manual"
