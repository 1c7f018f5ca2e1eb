"""Headless GIF rendering of CartPole trajectories.

This module turns a recorded trajectory (cart positions and pole angles,
optionally with the actions taken) into an animated GIF.  It uses only
matplotlib's object-oriented API with the Agg canvas
(:class:`matplotlib.figure.Figure` + :class:`~matplotlib.animation.FuncAnimation`
+ :class:`~matplotlib.animation.PillowWriter`), never ``pyplot`` global state,
so it works on machines without a display and does not touch the global
backend.

Geometry follows Gymnasium's ``CartPole-v1`` conventions:

* ``x`` is the cart position in metres along the track (0 = centre);
* ``theta`` is the pole angle in radians, 0 = upright, positive = leaning
  clockwise (tip to the right); the pole tip is drawn at
  ``(x + 2 L sin(theta), pivot_y + 2 L cos(theta))`` where ``L`` is the pole
  half-length;
* action ``0`` pushes the cart left, action ``1`` pushes it right;
* an episode fails when ``|theta| > 12 deg`` or ``|x| > x_threshold``; frames
  in that state draw the pole in red.

:func:`render_policy` plays one greedy episode of a Q-table (the bot) with
:func:`cartq_jax.rollout` and renders it with :func:`render_gif`.

Example:
    >>> import numpy as np
    >>> from cartq_jax.render import render_gif
    >>> t = np.arange(200)
    >>> render_gif("run.gif", 0.01 * t, 0.1 * np.sin(t / 20), stride=2)
    PosixPath('run.gif')
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import pathlib
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle
from matplotlib.text import Annotation, Text
from PIL import Image

from cartq_jax import env as env_lib
from cartq_jax._files import atomic_path
from cartq_jax._struct import replace
from cartq_jax.evaluation import rollout
from cartq_jax.hparams import HParams, Shapes, make_hparams, validate

__all__ = ["THETA_THRESHOLD_RAD", "render_gif", "render_policy"]

#: Gymnasium CartPole pole-angle failure threshold: 12 degrees, in radians.
THETA_THRESHOLD_RAD: float = 12.0 * 2.0 * math.pi / 360.0

# Drawing constants (world units are metres unless noted).
_CART_WIDTH = 0.4  # m (Gymnasium: 50 px at 125 px/m)
_CART_HEIGHT = 0.24  # m (Gymnasium: 30 px at 125 px/m)
_TRACK_Y = 0.0  # m, height of the track line
_POLE_WIDTH_PT = 5.0  # points
_FIG_WIDTH_IN = 7.5  # inches (600 px at the default dpi=80)

_INFO_PT = 9.0  # points, overlay text size
_INFO_LINES = 2  # lines in the overlay text
_TITLE_PT = 11.0  # points
_TEXT_PAD_IN = 0.05  # inches, padding above/below the text band
_GIF_COLORS = 64  # palette size per GIF frame

_COLOR_TRACK = "#444444"
_COLOR_LIMIT = "#1f77b4"
_COLOR_CART = "#222222"
_COLOR_POLE = "#ca9865"  # Gymnasium's pole colour (202, 152, 101)
_COLOR_POLE_FAIL = "#e8221b"
_COLOR_AXLE = "#8184cb"  # Gymnasium's axle colour (129, 132, 203)
_COLOR_ACTION = "#2ca02c"


def _as_1d_float(name: str, values: Any) -> np.ndarray:
    """Convert ``values`` to a finite 1-D float64 array.

    Args:
        name: Argument name used in error messages.
        values: Anything :func:`numpy.asarray` accepts.

    Returns:
        A 1-D ``float64`` array.

    Raises:
        ValueError: If the array is not 1-D, is empty, or has non-finite entries.
    """
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name} is empty; need at least one step to render")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise ValueError(f"{name} has a non-finite value at index {bad}")
    return arr


class _FastPillowWriter(PillowWriter):
    """:class:`PillowWriter` that draws each frame once and quantizes fast.

    The stock writer re-renders the figure through ``savefig`` for every frame
    (after the animation has already drawn it) and leaves colour quantization
    to Pillow's slow default at save time. This subclass reads the Agg buffer
    of a single ``canvas.draw()`` and quantizes each frame immediately with
    Pillow's fast octree method, which roughly halves the render time. The
    figure's own ``dpi`` must equal the requested output dpi.
    """

    def grab_frame(self, **savefig_kwargs: Any) -> None:
        """Draw the figure once and store it as a palette image.

        Args:
            **savefig_kwargs: Accepted for API compatibility; ignored.
        """
        canvas = self.fig.canvas
        canvas.draw()
        rgb = np.asarray(canvas.buffer_rgba())[..., :3]
        frame = Image.fromarray(np.ascontiguousarray(rgb))
        self._frames.append(
            frame.quantize(
                colors=_GIF_COLORS,
                method=Image.Quantize.FASTOCTREE,
                dither=Image.Dither.NONE,
            )
        )


def _action_label(action: Any) -> tuple[str, int]:
    """Describe one action.

    Args:
        action: An action; ``0`` means push left and ``1`` push right
            (Gymnasium convention). Other values are shown verbatim.

    Returns:
        ``(label, direction)`` where ``direction`` is ``-1`` (left), ``+1``
        (right) or ``0`` (unknown / no arrow).
    """
    try:
        a = int(action)
        is_int = float(action) == a
    except (TypeError, ValueError):
        is_int = False
    if is_int and a == 0:
        return "action 0 (\u2190 push left)", -1
    if is_int and a == 1:
        return "action 1 (push right \u2192)", 1
    return f"action {action!s}", 0


def _check_out(path: str | os.PathLike[str], overwrite: bool) -> pathlib.Path:
    """The output file, checked: a ``.gif`` in an existing folder, new unless
    ``overwrite``."""
    out = pathlib.Path(path)
    if out.suffix.lower() != ".gif":
        raise ValueError(f"path must end in '.gif', got {str(out)!r}")
    if out.exists() and not overwrite:
        raise FileExistsError(f"refusing to overwrite existing file {str(out)!r}; pass overwrite=True")
    if not out.parent.is_dir():  # checked here: atomic_path would create it
        raise FileNotFoundError(f"folder {str(out.parent)!r} does not exist")
    return out


def _check_count(name: str, value: Any) -> int:
    if not (isinstance(value, (int, np.integer)) and value >= 1):
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def _check_actions(actions: Sequence[Any] | np.ndarray | None, n: int) -> list[Any] | None:
    """``actions`` as a list of length ``n`` or ``n - 1``, or None."""
    if actions is None:
        return None
    act_arr = np.asarray(actions)
    if act_arr.ndim != 1 or act_arr.size not in (n, n - 1):
        raise ValueError(f"actions must be 1-D with length n={n} or n-1={n - 1}, got shape {act_arr.shape}")
    return act_arr.tolist()


def render_gif(
    path: str | os.PathLike[str],
    x: Any,
    theta: Any,
    *,
    actions: Sequence[Any] | np.ndarray | None = None,
    tau: float = 0.02,
    x_threshold: float = 2.4,
    pole_half_length: float = 0.5,
    title: str | None = None,
    fps: float = 50,
    stride: int = 1,
    dpi: float = 80,
    overwrite: bool = False,
    theta_threshold: float = THETA_THRESHOLD_RAD,
) -> pathlib.Path:
    """Render a CartPole trajectory to an animated GIF.

    One frame is drawn per recorded step ``k`` in ``range(0, n, stride)``, so
    the GIF has ``ceil(n / stride)`` frames. Each frame shows the track, the
    track limits at ``+/-x_threshold``, the cart, the pole, and a text overlay
    with ``step k / n-1`` (0-based step index over the last index),
    ``t = k * tau`` seconds, ``x`` in metres, ``theta`` in degrees and, if
    given, the action with an arrow in the push direction. The pole is drawn
    red in every frame whose state violates the failure condition
    ``|theta| > theta_threshold or |x| > x_threshold``.

    The file is written atomically (:func:`cartq_jax._files.atomic_path`):
    frames are rendered into a temporary ``.gif`` in the same folder, which is
    then renamed onto ``path`` (mode ``0o644``), so readers never see a partial
    file and a failed render leaves nothing behind.

    Args:
        path: Output file; must end in ``.gif``. Its folder must exist.
        x: Cart positions, metres, shape ``(n,)``.
        theta: Pole angles, radians (0 = upright, positive = tip to the
            right), shape ``(n,)``.
        actions: Optional actions, length ``n`` (action taken at each state)
            or ``n - 1`` (actions between consecutive states; the last frame
            then shows none). ``0`` = push left, ``1`` = push right; other
            values are shown as text without an arrow.
        tau: Time between recorded steps, seconds (Gymnasium: 0.02).
        x_threshold: Track half-length / cart position failure limit, metres.
        pole_half_length: Pole half-length ``L``, metres; the pole is drawn
            ``2 L`` long (Gymnasium: 0.5).
        title: Optional title drawn at the top of every frame.
        fps: GIF playback rate, frames per second. Real-time playback is
            ``1 / (tau * stride)``. GIF delays have 10 ms resolution.
        stride: Render every ``stride``-th step (``>= 1``).
        dpi: Output resolution, pixels per inch. The figure is 7.5 in wide, so
            the default ``dpi=80`` gives 600-pixel-wide frames.
        overwrite: Replace ``path`` if it already exists.
        theta_threshold: Pole-angle failure limit, radians (default 12 deg).

    Returns:
        ``path`` as a :class:`pathlib.Path`.

    Raises:
        ValueError: If ``x``/``theta`` are empty, not 1-D, non-finite, or of
            different lengths; if ``actions`` has the wrong length; if a
            numeric option is out of range; or if ``path`` does not end in
            ``.gif``.
        FileExistsError: If ``path`` exists and ``overwrite`` is false.
        FileNotFoundError: If the folder of ``path`` does not exist.
    """
    out = _check_out(path, overwrite)
    xs = _as_1d_float("x", x)
    thetas = _as_1d_float("theta", theta)
    if xs.shape != thetas.shape:
        raise ValueError(f"x and theta must have equal lengths, got len(x)={xs.size} and len(theta)={thetas.size}")
    acts = _check_actions(actions, int(xs.size))
    stride = _check_count("stride", stride)
    for name, value in (
        ("tau", tau),
        ("x_threshold", x_threshold),
        ("pole_half_length", pole_half_length),
        ("fps", fps),
        ("dpi", dpi),
        ("theta_threshold", theta_threshold),
    ):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive finite number, got {value!r}")

    episode = _Episode(xs, thetas, acts, float(tau), float(x_threshold), float(theta_threshold))
    _fig, anim = _build_figure(
        episode, list(range(0, xs.size, stride)), pole_half_length=float(pole_half_length), title=title, dpi=float(dpi)
    )
    with atomic_path(out) as tmp:
        anim.save(tmp, writer=_FastPillowWriter(fps=fps), dpi=dpi)
    return out


# ---------------------------------------------------------------------- drawing


@dataclasses.dataclass(frozen=True)
class _Episode:
    """A checked trajectory and the rules that say when it failed."""

    xs: np.ndarray  # cart positions, metres, (n,)
    thetas: np.ndarray  # pole angles, radians, (n,)
    acts: list[Any] | None  # actions, length n or n - 1
    tau: float  # seconds per step
    x_threshold: float  # metres
    theta_threshold: float  # radians

    def failed(self, k: int) -> bool:
        return abs(float(self.thetas[k])) > self.theta_threshold or abs(float(self.xs[k])) > self.x_threshold


@dataclasses.dataclass(frozen=True)
class _Layout:
    """World extent (metres) and figure height (inches) of one animation."""

    pole_len: float  # drawn pole length, 2 L
    pivot_y: float  # height of the pole's pivot (top of the cart)
    half_w: float  # the view spans [-half_w, half_w] in x
    y_lo: float
    y_hi: float
    fig_h: float  # inches
    title_in: float  # inches taken by the title (0 without one)


@dataclasses.dataclass(frozen=True)
class _Artists:
    """The artists that change from frame to frame."""

    cart: Rectangle
    pole: Line2D
    axle: Line2D
    info: Text
    arrow: Annotation | None  # None without actions

    def all(self) -> tuple[Any, ...]:
        return (self.cart, self.pole, self.axle, self.info, *([self.arrow] if self.arrow is not None else []))


def _layout(xs: np.ndarray, x_threshold: float, pole_half_length: float, has_title: bool) -> _Layout:
    """The whole track plus margin, widened if the cart leaves it, with equal
    metres-per-inch in x and y; a band above the pole's highest reach holds
    the text so it never covers the scene."""
    pole_len = 2.0 * pole_half_length
    pivot_y = _TRACK_Y + _CART_HEIGHT
    half_w = max(x_threshold, float(np.max(np.abs(xs)))) + pole_len * 0.6 + 0.3
    in_per_m = _FIG_WIDTH_IN / (2.0 * half_w)
    y_lo = _TRACK_Y - 0.35
    scene_top = pivot_y + pole_len + 0.1
    title_in = (_TITLE_PT * 1.3 / 72.0) if has_title else 0.0
    info_in = _INFO_LINES * _INFO_PT * 1.25 / 72.0
    band_in = _TEXT_PAD_IN + title_in + info_in + _TEXT_PAD_IN
    fig_h = max((scene_top - y_lo) * in_per_m + band_in, band_in + 0.8)
    return _Layout(pole_len, pivot_y, half_w, y_lo, y_lo + fig_h / in_per_m, fig_h, title_in)


def _new_figure(layout: _Layout, dpi: float) -> tuple[Figure, Axes]:
    """A figure on its own Agg canvas, with one borderless axes over all of it."""
    fig = Figure(figsize=(_FIG_WIDTH_IN, layout.fig_h), dpi=dpi, facecolor="white")
    canvas = FigureCanvasAgg(fig)
    # FuncAnimation asks for a redraw after every update and the writer draws
    # again to grab the frame; make the former a no-op so each frame is drawn
    # exactly once (this canvas is private to this figure).
    canvas.draw_idle = lambda *args, **kwargs: None  # type: ignore[method-assign]
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_xlim(-layout.half_w, layout.half_w)
    ax.set_ylim(layout.y_lo, layout.y_hi)
    ax.set_axis_off()
    return fig, ax


def _draw_track(ax: Axes, x_threshold: float) -> None:
    """The track line and its two limits, dashed and labelled in metres."""
    ax.axhline(_TRACK_Y, color=_COLOR_TRACK, lw=1.5, zorder=1)
    for sx in (-x_threshold, x_threshold):
        ax.plot([sx, sx], [_TRACK_Y - 0.12, _TRACK_Y + 0.45], color=_COLOR_LIMIT, lw=2.0, ls="--", zorder=1)
        ax.text(sx, _TRACK_Y - 0.15, f"{sx:+.1f} m", ha="center", va="top", fontsize=8, color=_COLOR_LIMIT)


def _draw_title(fig: Figure, title: str, layout: _Layout) -> None:
    y = 1.0 - _TEXT_PAD_IN / layout.fig_h
    fig.text(0.5, y, title, ha="center", va="top", fontsize=_TITLE_PT, weight="bold")


def _add_moving_artists(fig: Figure, ax: Axes, layout: _Layout, with_arrow: bool) -> _Artists:
    """The cart, pole, axle, overlay text and (with actions) the push arrow,
    created once and updated in place by :func:`_draw_frame`."""
    cart = Rectangle((0.0, 0.0), _CART_WIDTH, _CART_HEIGHT, color=_COLOR_CART, zorder=3)
    ax.add_patch(cart)
    (pole,) = ax.plot([], [], color=_COLOR_POLE, lw=_POLE_WIDTH_PT, solid_capstyle="round", zorder=4)
    (axle,) = ax.plot([], [], "o", color=_COLOR_AXLE, markersize=_POLE_WIDTH_PT * 0.9, zorder=5)
    info_y = 1.0 - (_TEXT_PAD_IN + layout.title_in) / layout.fig_h
    info = fig.text(
        0.01, info_y, "", ha="left", va="top", fontsize=_INFO_PT, family="monospace", linespacing=1.15, zorder=6
    )
    arrow = None
    if with_arrow:
        arrow_props = {"arrowstyle": "-|>", "color": _COLOR_ACTION, "lw": 2.5}
        arrow = ax.annotate("", xy=(0.0, 0.0), xytext=(0.0, 0.0), arrowprops=arrow_props, zorder=6)
    return _Artists(cart, pole, axle, info, arrow)


def _place_cart_and_pole(artists: _Artists, layout: _Layout, cx: float, th: float, failed: bool) -> None:
    artists.cart.set_xy((cx - 0.5 * _CART_WIDTH, _TRACK_Y))
    tip_x = cx + layout.pole_len * math.sin(th)
    tip_y = layout.pivot_y + layout.pole_len * math.cos(th)
    artists.pole.set_data([cx, tip_x], [layout.pivot_y, tip_y])
    artists.pole.set_color(_COLOR_POLE_FAIL if failed else _COLOR_POLE)
    artists.axle.set_data([cx], [layout.pivot_y])


def _place_arrow(arrow: Annotation, acts: list[Any], k: int, cx: float) -> str:
    """Point the arrow in the push direction of action ``k`` (hide it for no
    or an unknown action); return the action's label."""
    label, direction = _action_label(acts[k]) if k < len(acts) else ("action -", 0)
    if direction:
        start = cx + direction * 0.5 * _CART_WIDTH
        y = _TRACK_Y + 0.5 * _CART_HEIGHT
        arrow.set_position((start, y))
        arrow.xy = (start + direction * 0.35, y)
    arrow.set_visible(bool(direction))
    return label


def _draw_frame(artists: _Artists, layout: _Layout, episode: _Episode, k: int) -> tuple[Any, ...]:
    """Update the moving artists to step ``k``; return them."""
    cx, th = float(episode.xs[k]), float(episode.thetas[k])
    failed = episode.failed(k)
    _place_cart_and_pole(artists, layout, cx, th, failed)
    head = f"step {k} / {episode.xs.size - 1}   t = {k * episode.tau:.2f} s"
    if artists.arrow is not None and episode.acts is not None:
        head += f"   {_place_arrow(artists.arrow, episode.acts, k, cx)}"
    state = f"x = {cx:+.3f} m   \u03b8 = {math.degrees(th):+.2f}\u00b0" + ("   FAILED" if failed else "")
    artists.info.set_text(f"{head}\n{state}")
    return artists.all()


def _build_figure(
    episode: _Episode, frames: list[int], *, pole_half_length: float, title: str | None, dpi: float
) -> tuple[Figure, FuncAnimation]:
    """Create the figure, its artists and the animation that draws steps ``frames``.

    Returns:
        ``(figure, animation)``: a :class:`Figure` on an Agg canvas and the
        :class:`FuncAnimation` driving it (call its ``save`` to render).
    """
    layout = _layout(episode.xs, episode.x_threshold, pole_half_length, has_title=bool(title))
    fig, ax = _new_figure(layout, dpi)
    _draw_track(ax, episode.x_threshold)
    if title:
        _draw_title(fig, title, layout)
    artists = _add_moving_artists(fig, ax, layout, with_arrow=episode.acts is not None)
    anim = FuncAnimation(
        fig,
        functools.partial(_draw_frame, artists, layout, episode),
        frames=frames,
        init_func=lambda: (),
        blit=False,
        repeat=False,
        cache_frame_data=False,
    )
    return fig, anim


# ---------------------------------------------------------------------- policies


def check_policy(q_table: Any, bins: Sequence[int], bounds: Sequence[Sequence[float]]) -> tuple[HParams, np.ndarray]:
    """``(hparams, table)`` for a table and its discretizer, checked.

    Raises:
        ValueError: naming what is wrong with the bins, the bounds or the table's shape.
    """
    bins_arr = np.asarray(bins)
    bounds_arr = np.asarray(bounds, dtype=np.float64)
    if bins_arr.shape != (4,) or not np.issubdtype(bins_arr.dtype, np.integer):
        raise ValueError(f"bins must be 4 integers, got {bins_arr.tolist()!r}")
    if bounds_arr.shape != (4, 2):
        raise ValueError(f"bounds must be 4 (low, high) pairs, got shape {bounds_arr.shape}")
    hparams = make_hparams(bins=tuple(int(b) for b in bins_arr), bounds=bounds_arr.tolist())
    validate(hparams)  # bins >= 1, finite bounds with low < high
    rows = int(np.prod(bins_arr.astype(np.int64)))
    table = np.asarray(q_table)
    if table.ndim != 2 or table.shape[1] != env_lib.NUM_ACTIONS or table.shape[0] < rows:
        raise ValueError(
            f"q_table must have shape (>= prod(bins) = {rows}, {env_lib.NUM_ACTIONS}), got {table.shape} "
            f"for bins {bins_arr.tolist()}"
        )
    return hparams, table


def _capped_rules(env_params: env_lib.EnvParams | None, max_steps: int) -> env_lib.EnvParams:
    """``env_params`` (default CartPole-v1) with at most ``max_steps`` steps."""
    params = env_lib.EnvParams(max_steps_in_episode=max_steps) if env_params is None else env_params
    cap = min(int(np.asarray(params.max_steps_in_episode)), max_steps)
    return replace(params, max_steps_in_episode=np.int32(cap))


def _gif_options(params: env_lib.EnvParams, stride: int) -> dict[str, Any]:
    """:func:`render_gif` options from the rules: geometry, limits, real time."""
    tau = float(np.asarray(params.tau))
    return {
        "tau": tau,
        "x_threshold": float(np.asarray(params.x_threshold)),
        "theta_threshold": float(np.asarray(params.theta_threshold_radians)),
        "pole_half_length": float(np.asarray(params.length)),
        "fps": 1.0 / (tau * stride),
    }


def render_policy(
    path: str | os.PathLike[str],
    q_table: Any,
    *,
    bins: Sequence[int],
    bounds: Sequence[Sequence[float]],
    key: Any = None,
    seed: int = 0,
    env_params: env_lib.EnvParams | None = None,
    max_steps: int = 500,
    stride: int = 1,
    title: str | None = None,
    overwrite: bool = False,
    **gif_kwargs: Any,
) -> tuple[pathlib.Path, int]:
    """Play one greedy episode of a Q-table and render it to an animated GIF.

    The table's discretizer is rebuilt from ``bins`` and ``bounds``, one
    episode is played with :func:`cartq_jax.rollout` (greedy, no exploration)
    and the frames of that episode are kept: the ``length`` states the agent
    acted in plus the final state (drawn with a red pole if the episode
    failed), ``length + 1`` frames, of which every ``stride``-th is drawn.
    The title names the episode length and whether the pole fell or the
    episode reached its step limit.

    Args:
        path: Output ``.gif`` file; its folder must exist.
        q_table: Action values, shape ``(rows, 2)`` with ``rows >= prod(bins)``
            (a padded table is fine; only the first ``prod(bins)`` rows are
            visited).
        bins: Bin count per observation dimension, 4 ints ``>= 1``.
        bounds: ``(low, high)`` per dimension, 4 pairs.
        key: Typed PRNG key for the start state; default
            ``jax.random.key(seed)``.
        seed: Start-state seed, used only when ``key`` is None.
        env_params: Rules to play under (unbatched); default Gymnasium's
            ``CartPole-v1`` physics with the step limit set to ``max_steps``.
            Given rules are capped at
            ``min(env_params.max_steps_in_episode, max_steps)`` steps.
        max_steps: Longest episode to play and draw, steps, ``>= 1``.
        stride: Draw every ``stride``-th frame (``>= 1``).
        title: Title prefix; default ``"Greedy Q-table policy"``. The episode
            length is appended.
        overwrite: Replace ``path`` if it exists.
        **gif_kwargs: Passed on to :func:`render_gif` (``fps``, ``dpi``, ...).
            By default ``tau``, ``x_threshold``, ``theta_threshold`` and
            ``pole_half_length`` come from the rules, and ``fps`` is real time,
            ``1 / (tau * stride)``.

    Returns:
        ``(path, episode_length)``: the GIF as a :class:`pathlib.Path` and the
        number of steps the pole stayed up.

    Raises:
        ValueError: If the table, bins or bounds are malformed or disagree, or
            an option is out of range (see also :func:`render_gif`).
        FileExistsError: If ``path`` exists and ``overwrite`` is false.
        FileNotFoundError: If the folder of ``path`` does not exist.
    """
    out = _check_out(path, overwrite)
    max_steps = _check_count("max_steps", max_steps)
    stride = _check_count("stride", stride)
    hparams, table = check_policy(q_table, bins, bounds)
    params = _capped_rules(env_params, max_steps)
    cap = int(params.max_steps_in_episode)
    shapes = Shapes(num_states=int(table.shape[0]), max_edges=max(int(b) for b in bins) - 1, max_episodes=1)
    key = jax.random.key(seed) if key is None else key
    frames = rollout(key, jnp.asarray(table, dtype=jnp.result_type(float)), hparams, shapes, cap, params)
    length = int(frames["length"])
    xs = np.asarray(frames["x"])[: length + 1]
    thetas = np.asarray(frames["theta"])[: length + 1]
    options = {**_gif_options(params, stride), **gif_kwargs}
    x_limit, theta_limit = float(params.x_threshold), float(params.theta_threshold_radians)
    fell = abs(float(xs[-1])) > x_limit or abs(float(thetas[-1])) > theta_limit
    outcome = f"fell after {length} steps" if fell else f"balanced {length} steps (limit {cap})"
    written = render_gif(
        out,
        xs,
        thetas,
        actions=np.asarray(frames["action"])[:length],
        title=f"{title or 'Greedy Q-table policy'}: {outcome}",
        stride=stride,
        overwrite=overwrite,
        **options,
    )
    return written, length
