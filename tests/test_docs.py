"""The README and docs/ as a newcomer reads them: every link leads somewhere, no
placeholder is left to fill in, the paper is named, the wiring diagram says what the
config says, and the dense measurements table comes last."""

from __future__ import annotations

import re
import struct
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from rolle.config import Config, load

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md")), ROOT / "models" / "README.md"]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    heads = re.findall(r"^#+\s+(.*)$", page.read_text(encoding="utf-8"), flags=re.M)
    return {slug(h) for h in heads}


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_leads_to_a_file_and_heading_that_exist(page):
    broken = []
    for target in LINK.findall(page.read_text(encoding="utf-8")):
        if re.match(r"^[a-z]+:", target):  # https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists() or (anchor and dest.suffix == ".md" and anchor not in anchors(dest)):
            broken.append(target)
    assert broken == []


def test_no_placeholder_is_left_for_the_reader_to_fill_in():
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        assert "<the RollE repository>" not in text, page
        assert not re.search(r"git clone <[^>]+>", text), page


def test_the_readme_names_the_paper_and_its_price():
    text = " ".join(README.read_text(encoding="utf-8").split())  # as rendered: lines joined
    assert "Affordable Modular Autonomous Vehicle Development Platform" in text
    assert "Benedict Quartey" in text and "G. Ayorkor Korsah" in text
    assert "Ashesi University" in text and "$250" in text


def test_the_readme_links_every_guide_in_docs():
    text = README.read_text(encoding="utf-8")
    for guide in sorted((ROOT / "docs").glob("*.md")):
        assert f"(docs/{guide.name}" in text, f"README does not link docs/{guide.name}"


def test_the_readme_shows_the_page_and_the_wiring():
    text = README.read_text(encoding="utf-8")
    assert "](docs/page.png)" in text and "](docs/wiring.svg)" in text


def test_the_page_screenshot_is_a_small_png():
    data = (ROOT / "docs" / "page.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    assert width >= 1000 and height >= 560
    assert len(data) < 300_000, f"{len(data)} bytes: keep the clone small"


def test_the_wiring_diagram_says_what_the_config_defaults_say():
    svg = ROOT / "docs" / "wiring.svg"
    text = " ".join(t for t in ET.parse(svg).getroot().itertext())
    for cfg in (Config(), load(ROOT / "deploy" / "rolle-pi.toml")):
        assert f"[steering] channel = {cfg.steering.channel}" in text
        assert f"[throttle] channel = {cfg.throttle.channel}" in text
        assert f"hw.pca9685_address = {cfg.hw.pca9685_address:#04x}" in text
        assert f"hw.i2c_bus = {cfg.hw.i2c_bus}" in text
        assert f"hw.pwm_frequency_hz = {cfg.hw.pwm_frequency_hz:g}" in text
        s, t = cfg.steering, cfg.throttle
        assert f"left {s.left_us:g}, centre {s.center_us:g}," in text
        assert f"neutral {t.neutral_us:g} µs" in text  # its ends are the car's: calibrated
    assert "camera.rotation = 180" in text  # deploy/rolle-pi.toml: the paper's camera
    assert load(ROOT / "deploy" / "rolle-pi.toml").camera.rotation == 180
    for part in ("Raspberry Pi", "PCA9685", "servo", "ESC", "battery", "camera", "Pilot"):
        assert part.lower() in text.lower(), part


def test_the_measurements_table_comes_last():
    sections = re.findall(r"^## (.*)$", README.read_text(encoding="utf-8"), flags=re.M)
    assert sections[-1] == "Measurements"
