"""Tests for :mod:`cartq_jax.render` (headless CartPole GIF rendering)."""

from __future__ import annotations

import math
import pathlib
import re

import numpy as np
import pytest
from PIL import Image

from cartq_jax import render
from cartq_jax.render import render_gif

POLE_RGB = (202, 152, 101)  # render._COLOR_POLE
FAIL_RGB = (232, 34, 27)  # render._COLOR_POLE_FAIL
ACTION_RGB = (44, 160, 44)  # render._COLOR_ACTION


def _frame_rgb(path: pathlib.Path, index: int = 0) -> np.ndarray:
    """Return frame ``index`` of a GIF as an ``(H, W, 3)`` uint8 array."""
    with Image.open(path) as img:
        img.seek(index)
        return np.asarray(img.convert("RGB"))


def _mask(rgb: np.ndarray, colour: tuple[int, int, int], tol: int = 25) -> np.ndarray:
    """Boolean mask of pixels within ``tol`` (per channel) of ``colour``."""
    diff = np.abs(rgb.astype(np.int16) - np.asarray(colour, dtype=np.int16))
    return np.all(diff <= tol, axis=-1)


def _centroid_col(mask: np.ndarray) -> float:
    """Mean column index of the ``True`` pixels of ``mask``."""
    cols = np.nonzero(mask)[1]
    assert cols.size > 0, "colour not found in frame"
    return float(cols.mean())


def test_colour_constants_match_module() -> None:
    # The pixel tests below rely on these colours; keep them in sync.
    from matplotlib.colors import to_rgb

    for name, rgb in (
        ("_COLOR_POLE", POLE_RGB),
        ("_COLOR_POLE_FAIL", FAIL_RGB),
        ("_COLOR_ACTION", ACTION_RGB),
    ):
        got = tuple(round(255 * c) for c in to_rgb(getattr(render, name)))
        assert got == rgb, name


@pytest.mark.parametrize(("n", "stride"), [(23, 1), (23, 5), (20, 5), (7, 10)])
def test_writes_valid_animated_gif(tmp_path: pathlib.Path, n: int, stride: int) -> None:
    t = np.arange(n)
    out = tmp_path / "run.gif"
    result = render_gif(out, 0.05 * t, 0.1 * np.sin(t / 3.0), stride=stride, fps=25, title="test")
    assert result == out
    assert isinstance(result, pathlib.Path)
    assert out.stat().st_size > 0
    expected = math.ceil(n / stride)
    with Image.open(out) as img:
        assert img.format == "GIF"
        assert img.n_frames == expected
        assert img.is_animated == (expected > 1)
        assert img.info["duration"] == 40  # 1000 / fps ms
        w, h = img.size
        assert w == 600  # 7.5 in at dpi=80
        assert 100 < h < w


def test_accepts_lists_and_dpi(tmp_path: pathlib.Path) -> None:
    out = render_gif(tmp_path / "a.gif", [0.0, 0.1, 0.2], [0.0, 0.01, 0.02], dpi=40)
    with Image.open(out) as img:
        assert img.n_frames == 3
        assert img.size[0] == 300


@pytest.mark.parametrize("x0", [0.0, 1.0])
def test_pole_leans_in_sign_of_theta(tmp_path: pathlib.Path, x0: float) -> None:
    cols = {}
    for sign in (+1, -1):
        out = tmp_path / f"lean_{sign}.gif"
        render_gif(out, [x0, x0], [sign * 0.2, sign * 0.2])
        rgb = _frame_rgb(out)
        pole = _mask(rgb, POLE_RGB)
        assert pole.sum() > 50  # a visible pole
        assert not _mask(rgb, FAIL_RGB).any()  # 0.2 rad < 12 deg: not failed
        cols[sign] = _centroid_col(pole)
    # Cart centre column: world x maps linearly onto the (symmetric) view.
    width = rgb.shape[1]
    upright = tmp_path / "upright.gif"
    render_gif(upright, [x0, x0], [0.0, 0.0])
    centre = _centroid_col(_mask(_frame_rgb(upright), POLE_RGB))
    if x0 == 0.0:
        assert abs(centre - width / 2) < 3
    # Pole mass is right of the pivot for theta > 0, left for theta < 0,
    # symmetrically, by several pixels (tip offset 2L sin 0.2 ~ 0.2 m).
    assert cols[+1] > centre + 5
    assert cols[-1] < centre - 5
    assert abs((cols[+1] - centre) - (centre - cols[-1])) < 2


def test_pole_tip_is_above_pivot(tmp_path: pathlib.Path) -> None:
    out = render_gif(tmp_path / "up.gif", [0.0, 0.0], [0.0, 0.0])
    rows = np.nonzero(_mask(_frame_rgb(out), POLE_RGB))[0]
    # 2L = 1 m tall pole at ~80 px/m: a long vertical run of pole pixels.
    assert rows.max() - rows.min() > 50


@pytest.mark.parametrize(
    ("x", "theta", "failed"),
    [
        (0.0, math.radians(11.0), False),
        (0.0, math.radians(13.0), True),
        (0.0, -math.radians(13.0), True),
        (2.3, 0.0, False),
        (2.5, 0.0, True),
        (-2.5, 0.0, True),
    ],
)
def test_pole_turns_red_on_failure(tmp_path: pathlib.Path, x: float, theta: float, failed: bool) -> None:
    out = render_gif(tmp_path / "f.gif", [x, x], [theta, theta])
    rgb = _frame_rgb(out)
    red = _mask(rgb, FAIL_RGB).sum()
    normal = _mask(rgb, POLE_RGB).sum()
    if failed:
        assert red > 50 and normal < red // 20
    else:
        assert red == 0 and normal > 50


def test_red_is_per_frame(tmp_path: pathlib.Path) -> None:
    out = render_gif(tmp_path / "g.gif", [0.0, 0.0, 0.0], [0.0, 0.5, 0.0])
    assert not _mask(_frame_rgb(out, 0), FAIL_RGB).any()
    assert _mask(_frame_rgb(out, 1), FAIL_RGB).sum() > 50
    assert not _mask(_frame_rgb(out, 2), FAIL_RGB).any()


@pytest.mark.parametrize("n_actions", [3, 2])
def test_action_arrow_points_in_push_direction(tmp_path: pathlib.Path, n_actions: int) -> None:
    out = render_gif(tmp_path / "act.gif", [0.0] * 3, [0.0] * 3, actions=[1, 0, 1][:n_actions])
    centre = _centroid_col(_mask(_frame_rgb(out, 0), POLE_RGB))
    right = _centroid_col(_mask(_frame_rgb(out, 0), ACTION_RGB))
    left = _centroid_col(_mask(_frame_rgb(out, 1), ACTION_RGB))
    assert right > centre + 10
    assert left < centre - 10
    last = _mask(_frame_rgb(out, 2), ACTION_RGB).sum()
    if n_actions == 3:
        assert last > 0
    else:  # n-1 actions: no action for the final state
        assert last == 0


def test_atomic_write_leaves_no_temp_files(tmp_path: pathlib.Path) -> None:
    (tmp_path / "other.txt").write_text("keep")
    out = render_gif(tmp_path / "clean.gif", np.zeros(5), np.zeros(5), stride=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clean.gif", "other.txt"]
    # Normal permissions (cartq_jax._files.atomic_path: 0o644), not mkstemp's 0600.
    assert out.stat().st_mode & 0o777 == 0o644


def test_missing_folder_is_not_created(tmp_path: pathlib.Path) -> None:
    out = tmp_path / "missing" / "run.gif"
    with pytest.raises(FileNotFoundError, match="missing"):
        render_gif(out, np.zeros(3), np.zeros(3))
    assert list(tmp_path.iterdir()) == []


def test_failed_render_leaves_nothing(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"n": 0}
    original = render._FastPillowWriter.grab_frame

    def flaky(self, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("boom")
        return original(self, **kwargs)

    monkeypatch.setattr(render._FastPillowWriter, "grab_frame", flaky)
    with pytest.raises(RuntimeError, match="boom"):
        render_gif(tmp_path / "broken.gif", np.zeros(5), np.zeros(5))
    assert list(tmp_path.iterdir()) == []


def test_refuses_overwrite_without_flag(tmp_path: pathlib.Path) -> None:
    out = tmp_path / "exists.gif"
    render_gif(out, np.zeros(3), np.zeros(3))
    before = out.read_bytes()
    with pytest.raises(FileExistsError, match=re.escape(str(out))):
        render_gif(out, np.zeros(4), np.zeros(4))
    assert out.read_bytes() == before
    render_gif(out, np.zeros(4), np.zeros(4), overwrite=True)
    with Image.open(out) as img:
        assert img.n_frames == 4
    assert [p.name for p in tmp_path.iterdir()] == ["exists.gif"]


@pytest.mark.parametrize(
    ("x", "theta", "kwargs", "match"),
    [
        ([0.0, 0.1, 0.2], [0.0, 0.1], {}, "equal lengths"),
        ([], [], {}, "empty"),
        (np.zeros((2, 2)), np.zeros((2, 2)), {}, "1-D"),
        ([0.0, np.nan], [0.0, 0.0], {}, "non-finite"),
        ([0.0] * 3, [0.0] * 3, {"actions": [0]}, "actions"),
        ([0.0] * 3, [0.0] * 3, {"stride": 0}, "stride"),
        ([0.0] * 3, [0.0] * 3, {"fps": 0}, "fps"),
        ([0.0] * 3, [0.0] * 3, {"tau": -0.02}, "tau"),
    ],
)
def test_invalid_inputs_raise_value_error(tmp_path: pathlib.Path, x, theta, kwargs, match: str) -> None:
    out = tmp_path / "bad.gif"
    with pytest.raises(ValueError, match=match):
        render_gif(out, x, theta, **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_rejects_non_gif_suffix(tmp_path: pathlib.Path) -> None:
    with pytest.raises(ValueError, match=r"\.gif"):
        render_gif(tmp_path / "out.png", [0.0], [0.0])


def test_single_step(tmp_path: pathlib.Path) -> None:
    out = render_gif(tmp_path / "one.gif", [0.0], [0.0], actions=[])
    with Image.open(out) as img:
        assert img.format == "GIF"
        assert img.n_frames == 1
