"""The one home of luminance (three meanings, three names) and the one list of scenes."""

from __future__ import annotations

import numpy as np
import pytest

from cbm.colour import REC709, grey, luminance, luminance_or_mean
from cbm.scenes import MITSUBA_SCENES, SCENES, SHADOW_RICH


def test_luminance_is_rec709_of_rgb_and_the_channel_of_grey() -> None:
    rgb = np.eye(3, dtype=np.float32)  # pure red, green, blue
    assert luminance(rgb).tolist() == pytest.approx([0.2126, 0.7152, 0.0722])
    assert float(REC709.sum()) == pytest.approx(1.0)
    g = np.array([[[0.25], [0.5]]], np.float32)
    assert luminance(g).tolist() == [[0.25, 0.5]] and luminance(g).dtype == np.float32
    with pytest.raises(ValueError, match="expected C = 1 or 3 channels, got shape"):
        luminance(np.ones((2, 2), np.float32))  # (H, W) is read as W channels: refused, not guessed


def test_luminance_or_mean_falls_back_to_the_channel_mean() -> None:
    rgb = np.random.default_rng(0).random((4, 5, 3)).astype(np.float32)
    np.testing.assert_allclose(luminance_or_mean(rgb), luminance(rgb), rtol=1e-6)
    two = np.array([[[0.2, 0.6]]], np.float32)
    assert luminance_or_mean(two).shape == (1, 1) and float(luminance_or_mean(two)[0, 0]) == pytest.approx(0.4)
    # one pixel gives the same answer as the whole image
    np.testing.assert_array_equal(luminance_or_mean(rgb[1:2, 2:3]), luminance_or_mean(rgb)[1:2, 2:3])


def test_grey_is_the_channel_mean_with_non_finite_values_zeroed() -> None:
    img = np.array([[[0.3, 0.6, 0.9], [np.nan, 1.0, 1.0]]], np.float32)
    np.testing.assert_allclose(grey(img), [[0.6, 0.0]], rtol=1e-6)
    flat = np.array([[1.0, np.inf]], np.float32)
    assert grey(flat).tolist() == [[1.0, 0.0]]


def test_one_scene_list_everywhere() -> None:
    from cbm.synth.scene import make_scene
    from rig.commands.capture import register
    from rig.config import SimCameraConfig

    assert set(SHADOW_RICH) < set(SCENES) and "matte" not in SHADOW_RICH
    for name in SCENES:
        assert make_scene(name, (8, 8)).name == name
        assert SimCameraConfig(driver="sim", scene=name).scene == name
    with pytest.raises(ValueError, match="unknown scene 'brick'"):
        make_scene("brick", (8, 8))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        SimCameraConfig(driver="sim", scene="brick")  # type: ignore[arg-type]
    import argparse

    sub = argparse.ArgumentParser().add_subparsers()
    register(sub)
    scene_arg = next(a for a in sub.choices["capture"]._actions if a.dest == "scene")
    check = scene_arg.type  # the built-in scenes, or mitsuba:NAME for the Mitsuba 3 scenes (cbm.scenes both)
    assert callable(check)
    for name in (*SCENES, *(f"mitsuba:{m}" for m in MITSUBA_SCENES)):
        assert check(name) == name
    for bad in ("brick", "mitsuba:brick", "mitsuba:", f"mitsuba:{SCENES[0]}"):
        with pytest.raises(argparse.ArgumentTypeError):
            check(bad)
