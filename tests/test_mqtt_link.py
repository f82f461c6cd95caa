"""The bridge's link to its broker: credentials from the environment, and TLS (mqtts://)."""

from __future__ import annotations

import asyncio
import logging
import shutil
import ssl
import subprocess

import pytest
from helpers import throttle_us, wait_until
from test_mqtt import (
    LIGHT,
    Mosquitto,
    bridge_up,
    broker_fixture,  # noqa: F401  (the `broker` fixture)
    mqtt_section,
    needs_mosquitto,
)

pytestmark = needs_mosquitto

NEUTRAL = 1500


def link_state(d) -> str | None:
    return (d.car.links.get("mqtt") or {}).get("state")


async def test_credentials_come_from_the_environment(start_daemon, tmp_path, monkeypatch):
    folder = tmp_path / "auth"
    folder.mkdir()
    passwords = folder / "passwords"
    subprocess.run(
        [shutil.which("mosquitto_passwd") or "/usr/bin/mosquitto_passwd", "-b", "-c",
         str(passwords), "rolle", "s3cret-pw"],
        check=True, capture_output=True,
    )  # fmt: skip
    passwords.chmod(0o600)
    secured = Mosquitto(folder, extra=f"allow_anonymous false\npassword_file {passwords}")
    secured.start()
    try:
        monkeypatch.setenv("ROLLE_MQTT_USERNAME", "rolle")
        monkeypatch.setenv("ROLLE_MQTT_PASSWORD", "wrong")
        async with start_daemon(mqtt=mqtt_section(secured), **LIGHT) as d:
            await wait_until(lambda: link_state(d) == "down", timeout=5.0)
            await asyncio.sleep(1.0)  # retries, refused each time, and the daemon runs on
            assert link_state(d) != "connected" and not d.task.done()
        monkeypatch.setenv("ROLLE_MQTT_PASSWORD", "s3cret-pw")
        async with start_daemon(mqtt=mqtt_section(secured, username="ignored"), **LIGHT) as d:
            await bridge_up(d)
            async with secured.client(username="rolle", password="s3cret-pw") as me:
                await me.publish("RollE_MKII/throttle", "0.3")
                await wait_until(lambda: throttle_us(d) > NEUTRAL + 50)
    finally:
        secured.kill()


def make_certificates(folder) -> dict:
    """A test CA and a server certificate for 127.0.0.1 and localhost, signed by it."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("needs openssl to make test certificates (apt-get install openssl)")

    def run(*args):
        subprocess.run([openssl, *args], check=True, capture_output=True, cwd=folder)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.crt", "-days", "2",
        "-subj", "/CN=RollE test CA")  # fmt: skip
    run("req", *ec, "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    (folder / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run("x509", "-req", "-in", "server.csr", "-CA", "ca.crt", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", "server.crt", "-days", "2", "-extfile", "san.ext")  # fmt: skip
    return {name: folder / f"{name}" for name in ("ca.crt", "server.crt", "server.key")}


async def test_a_tls_broker_with_its_own_ca(start_daemon, tmp_path):
    folder = tmp_path / "tls"
    folder.mkdir()
    files = make_certificates(folder)
    tls = Mosquitto(
        folder,
        extra=f"allow_anonymous true\ncafile {files['ca.crt']}\n"
        f"certfile {files['server.crt']}\nkeyfile {files['server.key']}",
    )
    tls.start()
    url = f"mqtts://127.0.0.1:{tls.port}"
    try:
        # Without the CA the certificate cannot be verified: no link, the daemon runs on.
        async with start_daemon(mqtt={"broker": url}, **LIGHT) as d:
            await wait_until(lambda: link_state(d) == "down", timeout=5.0)
            assert not d.task.done()
        async with start_daemon(mqtt={"broker": url, "ca_file": str(files["ca.crt"])}, **LIGHT) as d:  # fmt: skip
            await bridge_up(d)
            context = ssl.create_default_context(cafile=str(files["ca.crt"]))
            async with tls.client(tls_context=context) as me:
                await me.publish("RollE_MKII/throttle", "0.3")
                await wait_until(lambda: throttle_us(d) > NEUTRAL + 50)
            link = (await d.status())["mqtt"]
            assert (link["state"], link["broker"]) == ("connected", url)
    finally:
        tls.kill()


def test_a_missing_ca_file_is_a_start_up_error(tmp_path):
    from rolle.config import ConfigError, MqttConfig
    from rolle.mqtt import Bridge

    cfg = MqttConfig(broker="mqtts://127.0.0.1:8883", ca_file=str(tmp_path / "nope.pem"))
    with pytest.raises(ConfigError, match="mqtt.ca_file"):
        Bridge(cfg, car=None)


def test_a_password_without_a_username_is_a_start_up_error(monkeypatch):
    from rolle.config import ConfigError, MqttConfig
    from rolle.mqtt import Bridge

    monkeypatch.setenv("ROLLE_MQTT_PASSWORD", "pw")
    monkeypatch.delenv("ROLLE_MQTT_USERNAME", raising=False)
    with pytest.raises(ConfigError, match="without a username"):
        Bridge(MqttConfig(broker="mqtt://127.0.0.1"), car=None)


class _Car:
    def connect(self, kind, name):
        return None


@pytest.mark.parametrize(
    "broker", ["mqtt://10.0.0.5", "mqtt://broker.lan:1883", "mqtts://[fd00::1]"]
)
def test_a_broker_off_this_machine_without_a_login_is_refused_unless_allowed(broker, monkeypatch):
    from rolle.config import ConfigError, MqttConfig
    from rolle.mqtt import Bridge

    monkeypatch.delenv("ROLLE_MQTT_USERNAME", raising=False)
    with pytest.raises(ConfigError, match="anyone who can reach it could drive"):
        Bridge(MqttConfig(broker=broker), car=_Car())
    Bridge(MqttConfig(broker=broker, anonymous=True), car=_Car())  # said so: accepted
    Bridge(MqttConfig(broker=broker, username="car", password="pw"), car=_Car())


@pytest.mark.parametrize("broker", ["mqtt://127.0.0.1", "mqtt://localhost:1883", "mqtt://[::1]"])
def test_a_broker_on_this_machine_needs_no_login(broker, monkeypatch):
    from rolle.config import MqttConfig
    from rolle.mqtt import Bridge

    monkeypatch.delenv("ROLLE_MQTT_USERNAME", raising=False)
    Bridge(MqttConfig(broker=broker), car=_Car())


async def test_a_daemon_with_an_unusable_mqtt_login_stops_at_start_with_the_config_error(
    start_daemon, monkeypatch
):
    from rolle.config import ConfigError
    from rolle.daemon import _first  # what `rolle serve` reads to exit 2 with the message

    monkeypatch.setenv("ROLLE_MQTT_PASSWORD", "pw")
    monkeypatch.delenv("ROLLE_MQTT_USERNAME", raising=False)
    with pytest.raises(BaseException) as err:
        async with start_daemon(mqtt={"broker": "mqtt://127.0.0.1:1"}, **LIGHT):
            pass
    found = _first(err.value, (ConfigError,))
    assert found is not None and "without a username" in str(found)


async def test_two_cars_with_one_client_id_back_off_instead_of_fighting(
    start_daemon, broker, caplog
):
    # The broker drops the older of two clients with one id; each reconnect drops the other.
    caplog.set_level(logging.INFO, logger="rolle.mqtt")
    same = mqtt_section(broker, client_id="rolle-car")
    a = start_daemon(mqtt={**same, "prefix": "RollE/a/"}, **LIGHT)
    b = start_daemon(mqtt={**same, "prefix": "RollE/b/"}, **LIGHT)
    async with a as d1, b as d2:
        await asyncio.sleep(4.0)
        assert not d1.task.done() and not d2.task.done()
    connects = [r for r in caplog.records if r.getMessage().startswith("MQTT connected")]
    # Backing off (0.5, 1, 2 s...) each car connects about 3 times in 4 s, not every 0.5 s.
    assert 2 <= len(connects) <= 8
