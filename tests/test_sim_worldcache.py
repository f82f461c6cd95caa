"""The disk cache of built worlds: a second process reads the map instead of building it,
gets the same pixels, and any trouble with the cache (a bad file, a folder it cannot
write, the cache turned off) falls back to building, never to an error or a wrong map."""

from __future__ import annotations

import logging
import math
import os

import numpy as np
import pytest

from rolle.sim import world as world_mod
from rolle.sim import worldcache
from rolle.sim.track import build_track
from rolle.sim.world import World, world_for


def small_track(width: float = 0.4):
    a = np.linspace(0, 2 * math.pi, 40, endpoint=False)
    return build_track(np.stack([0.7 * np.cos(a), 0.5 * np.sin(a)], 1), width, "small")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "worlds"
    monkeypatch.setenv(worldcache.ENV, str(folder))
    world_mod._CACHE.clear()  # a fresh process, as far as worlds go
    yield folder
    world_mod._CACHE.clear()


def no_building(monkeypatch):
    def refuse(*_args, **_kwargs):
        raise AssertionError("the world was built, not read from the cache")

    monkeypatch.setattr(World, "_build", refuse)


def test_the_next_process_reads_the_same_world_instead_of_building_it(cache, monkeypatch):
    track = small_track()
    built = world_for(track, 7, randomize=True)
    assert len(list(cache.glob("*.npy"))) == 1
    world_mod._CACHE.clear()
    no_building(monkeypatch)
    read = world_for(track, 7, randomize=True)
    assert read is not built
    np.testing.assert_array_equal(read.image, built.image)
    assert read.look == built.look and read.border_bgr == built.border_bgr
    assert (read.res, read.x0, read.y1, read.size) == (built.res, built.x0, built.y1, built.size)
    assert (read.props is None) == (built.props is None)
    assert not read.image.flags.writeable  # shared: nobody may draw on it


def test_every_part_of_the_key_names_its_own_map(cache):
    track = small_track()
    base = dict(xy=track.xy, width=track.width, seed=1, shadows=True, randomize=False, unseen=False)
    names = {worldcache.key(**base)}
    for change in (
        {"seed": 2},
        {"width": 0.5},
        {"shadows": False},
        {"randomize": True},
        {"unseen": True},
        {"xy": track.xy + 0.001},
    ):
        names.add(worldcache.key(**(base | change)))
    assert len(names) == 7
    assert worldcache.key(**base) == worldcache.key(**base)  # and the same world, the same name


def test_an_edit_to_the_code_that_draws_worlds_never_reads_an_old_map(cache, monkeypatch):
    track = small_track()
    before = worldcache.key(track.xy, track.width, 1, shadows=True)
    monkeypatch.setattr(worldcache, "_CODE", "another version of world.py")
    assert worldcache.key(track.xy, track.width, 1, shadows=True) != before


@pytest.mark.parametrize("damage", ["truncated", "foreign", "garbage"])
def test_a_bad_file_is_replaced_by_a_fresh_build(cache, caplog, damage):
    track = small_track()
    good = world_for(track, 3).image.copy()
    (path,) = cache.glob("*.npy")
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "foreign":
        np.save(path, np.zeros((4, 4, 3), np.uint8))
    else:
        path.write_bytes(b"not a numpy file at all")
    world_mod._CACHE.clear()
    with caplog.at_level(logging.WARNING, logger="rolle.sim.worldcache"):
        again = world_for(track, 3)
    np.testing.assert_array_equal(again.image, good)
    assert any("building the world instead" in r.getMessage() for r in caplog.records)
    world_mod._CACHE.clear()
    stored = np.load(path, allow_pickle=False)  # the rebuilt map took its place
    np.testing.assert_array_equal(stored, good)


def test_a_folder_it_cannot_write_only_costs_the_build(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(worldcache.ENV, str(blocker / "worlds"))
    world_mod._CACHE.clear()
    track = small_track()
    world = world_for(track, 1)
    assert world.image.shape == (world.size[1], world.size[0], 3)
    assert worldcache.store("x.npy", world.image) is False
    world_mod._CACHE.clear()


def test_off_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv(worldcache.ENV, "off")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("HOME", str(tmp_path))
    world_mod._CACHE.clear()
    world_for(small_track(), 1)
    world_mod._CACHE.clear()
    assert worldcache.cache_dir() is None
    assert not any(tmp_path.rglob("*.npy"))


def test_the_default_folder_follows_xdg(tmp_path, monkeypatch):
    monkeypatch.delenv(worldcache.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert worldcache.cache_dir() == tmp_path / "xdg" / "rolle" / "worlds"


def test_the_least_recently_used_maps_go_first(tmp_path):
    sizes = {}
    for i, age in enumerate([300, 100, 200, 0]):  # seconds ago
        p = tmp_path / f"{i}.npy"
        np.save(p, np.zeros(1000, np.uint8))
        t = os.path.getmtime(p) - age
        os.utime(p, (t, t))
        sizes[p.name] = p.stat().st_size
    one = sizes["0.npy"]
    worldcache.prune(tmp_path, max_bytes=2 * one)
    assert sorted(p.name for p in tmp_path.glob("*.npy")) == ["1.npy", "3.npy"]


def test_a_map_that_does_not_fit_the_world_is_refused():
    track = small_track()
    with pytest.raises(ValueError, match="not this world's"):
        World(track, 1, image=np.zeros((10, 10, 3), np.uint8))


def test_the_coarser_detail_levels_are_kept_beside_the_map(cache, monkeypatch):
    """The renderer's pyramid is read back in the next process, the same pixels and
    transforms, without a resize; within a process it is made once per world."""
    track = small_track()
    built = world_for(track, 3).pyramid(3, 3, 64)
    assert len(built) == 3 and len(list(cache.glob("*.npy"))) == 3
    assert world_for(track, 3).pyramid(3, 3, 64) is built
    world_mod._CACHE.clear()

    def refuse(*_args, **_kwargs):
        raise AssertionError("a detail level was resized, not read from the cache")

    monkeypatch.setattr(world_mod, "coarser", refuse)
    read = world_for(track, 3).pyramid(3, 3, 64)
    for (a, ma), (b, mb) in zip(read, built, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_allclose(ma, mb, rtol=0, atol=1e-12)
        assert not a.flags.writeable


def test_a_damaged_detail_level_is_made_again(cache, caplog):
    track = small_track()
    want = world_for(track, 4).pyramid(3, 3, 64)
    level = next(p for p in cache.glob("*-x3-1.npy"))
    level.write_bytes(level.read_bytes()[:200])  # truncated
    world_mod._CACHE.clear()
    with caplog.at_level(logging.WARNING, logger="rolle.sim.worldcache"):
        got = world_for(track, 4).pyramid(3, 3, 64)
    assert "unreadable" in caplog.text or "not a" in caplog.text
    np.testing.assert_array_equal(got[1][0], want[1][0])
    assert level.stat().st_size > 200  # and stored again


def test_a_world_built_outside_the_cache_makes_its_pyramid_in_memory(cache):
    world = World(small_track(), 5)
    levels = world.pyramid(3, 3, 64)
    assert [lv[0].shape[:2] for lv in levels][1] == (world.size[1] // 3, world.size[0] // 3)
    assert not list(cache.glob("*.npy"))
