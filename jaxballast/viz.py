"""Matplotlib pictures of a ballast bed: grains coloured by a per-grain value, force chains,
metric time series.

Headless-safe: figures are built as :class:`matplotlib.figure.Figure` objects (no pyplot, no
GUI backend, no global figure registry) and written with :func:`save`. Every plotting function
takes an optional `ax` to draw into and returns the axes it drew on (:func:`plot_series`
returns the figure). This module imports the core; the core never imports it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure

from ._geometry import Shapes, world_vertices
from ._metrics import ForceChains

__all__ = ["plot_grains", "plot_force_chains", "plot_series", "save"]


def _new_axes(ax: Axes | None, figsize=(6.0, 4.5)) -> Axes:
    return Figure(figsize=figsize, layout="constrained").add_subplot() if ax is None else ax


def _polygons(shapes: Shapes, q, which: np.ndarray) -> list[np.ndarray]:
    """World vertex arrays ``(n_i, 2)`` (m) of the bodies selected by boolean `which`."""
    verts = np.asarray(world_vertices(shapes, q))
    vmask = np.asarray(shapes.vmask)
    return [verts[i][vmask[i]] for i in np.flatnonzero(which)]


def _grain_values(values, grain: np.ndarray) -> np.ndarray:
    """Per-grain values from a ``(bodies,)`` or ``(grains,)`` array."""
    values = np.asarray(values, dtype=float).reshape(-1)
    if values.shape[0] == grain.shape[0]:
        return values[grain]
    if values.shape[0] == int(grain.sum()):
        return values
    raise ValueError(
        f"values must have one entry per body ({grain.shape[0]}) or per grain "
        f"({int(grain.sum())}); got {values.shape[0]}"
    )


def plot_grains(
    shapes: Shapes,
    q,
    values=None,
    label: str = "",
    cmap: str = "viridis",
    ax: Axes | None = None,
    show_boundaries: bool = True,
) -> Axes:
    """Draw grains as filled polygons, optionally coloured by a per-grain value.

    **Arguments:**

    - `shapes`, `q`: bodies and ``(bodies, 3)`` poses ``(x, y, phi)`` (m, m, rad).
    - `values`: ``(bodies,)`` or ``(grains,)`` values (e.g. speed in m/s from the velocities,
      or :func:`~jaxballast._metrics.contact_force_per_grain` in N/m); adds a colour bar
      labelled `label`. ``None`` draws the grains in one colour.
    - `cmap`: matplotlib colour map name.
    - `ax`: axes to draw into; a new figure is made when ``None``.
    - `show_boundaries`: draw boundary bodies (``inv_mass = 0``) in grey.

    **Returns:** the axes (equal aspect, metres).
    """
    ax = _new_axes(ax)
    grain = np.asarray(shapes.inv_mass) > 0
    grains = PolyCollection(_polygons(shapes, q, grain), edgecolors="k", linewidths=0.4)
    if values is None:
        grains.set_facecolor("tan")
    else:
        grains.set_array(_grain_values(values, grain))
        grains.set_cmap(cmap)
        ax.figure.colorbar(grains, ax=ax, label=label)
    ax.add_collection(grains)
    if show_boundaries and not grain.all():
        walls = PolyCollection(_polygons(shapes, q, ~grain), facecolors="0.6", edgecolors="0.3")
        ax.add_collection(walls)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return ax


def plot_force_chains(
    chains: ForceChains,
    ax: Axes | None = None,
    max_width: float = 4.0,
    color: str = "tab:red",
) -> Axes:
    """Draw force chains: a line between the centres of each contacting pair, its width
    proportional to the pair's force (the largest force gets `max_width` points).

    **Arguments:**

    - `chains`: a :class:`~jaxballast._metrics.ForceChains` from
      :func:`~jaxballast._metrics.force_chain_segments` (``start``, ``end`` in m,
      ``magnitude`` in N/m, ``mask``).
    - `ax`: axes to draw into (e.g. the one :func:`plot_grains` returned); new when ``None``.

    **Returns:** the axes.
    """
    ax = _new_axes(ax)
    mask = np.asarray(chains.mask, bool)
    start, end = np.asarray(chains.start)[mask], np.asarray(chains.end)[mask]
    force = np.asarray(chains.magnitude, float)[mask]
    top = force.max() if force.size and force.max() > 0 else 1.0
    lines = LineCollection(np.stack([start, end], 1), linewidths=max_width * force / top)
    lines.set_color(color)
    lines.set_capstyle("round")
    ax.add_collection(lines)
    ax.set_aspect("equal")
    ax.autoscale_view()
    return ax


def plot_series(
    times,
    series: Mapping[str, np.ndarray],
    ax: Sequence[Axes] | Axes | None = None,
    time_label: str = "t (s)",
) -> Figure:
    """Plot metric time series, one subplot per entry, sharing the time axis.

    **Arguments:**

    - `times`: ``(T,)`` times (s).
    - `series`: name -> ``(T,)`` values, e.g. from :func:`~jaxballast._metrics.series`.
    - `ax`: one axes per series (or a single axes for a single series); new when ``None``.

    **Returns:** the figure.
    """
    names = list(series)
    if not names:
        raise ValueError("plot_series: series is empty")
    if ax is None:
        fig = Figure(figsize=(6.0, 1.8 * len(names) + 0.6), layout="constrained")
        axes = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
    else:
        axes = [ax] if isinstance(ax, Axes) else list(ax)
        if len(axes) != len(names):
            raise ValueError(f"plot_series: {len(names)} series but {len(axes)} axes")
    t = np.asarray(times)
    for a, name in zip(axes, names, strict=True):
        a.plot(t, np.asarray(series[name]))
        a.set_ylabel(name)
        a.grid(True, alpha=0.3)
    axes[-1].set_xlabel(time_label)
    return axes[0].figure


def save(fig: Figure | Axes, path, overwrite: bool = False, dpi: int = 150) -> Path:
    """Write a figure (or the figure of an axes) to `path`, format from the suffix.

    Raises `FileExistsError` if `path` exists and `overwrite` is False. Creates missing parent
    folders. **Returns:** the path written.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    (fig.figure if isinstance(fig, Axes) else fig).savefig(path, dpi=dpi)
    return path
