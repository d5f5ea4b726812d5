"""The cumulative pose-error curve as a PNG (matplotlib, Agg backend).

For ``N`` pose errors the curve gives, at each error ``x`` (degrees), the fraction of
pairs whose error is at most ``x``: the empirical distribution, a step function rising
by ``1/N`` at each sorted error ``e_i``, one curve per method, with the AUC thresholds
(5, 10, 20 degrees) marked. SuperGlue's AUC (:func:`dtvsfm_jax.metrics.pose.pose_auc`)
integrates the polyline through the same points ``(e_i, i/N)``. Failed pairs (180
degrees) keep the curve below 1. The figure is
rendered by the Agg canvas directly, so no interactive backend or global pyplot state is
involved. matplotlib is imported when a curve is drawn, not with this module: the
command line imports every sub-command, and matplotlib's import is a fifth of every
``dtvsfm`` start-up (``dtvsfm --help``: 1.6 s with it, 1.3 s without, on a 2-core CPU).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from dtvsfm_jax.errors import InputError
from dtvsfm_jax.metrics.pose import DEFAULT_THRESHOLDS_DEG

#: Largest error (degrees) on the horizontal axis.
MAX_ERROR_DEG = 30.0
#: Figure size (inches) and resolution of the PNG.
FIGURE_SIZE = (5.0, 3.5)
DPI = 120


def cumulative_curve(errors) -> tuple[np.ndarray, np.ndarray]:
    """``(x, recall)`` of the step curve: ``recall[i]`` pairs (as a fraction) have error <= ``x[i]``."""
    errors = np.sort(np.where(np.isfinite(np.asarray(errors, np.float64)), errors, np.inf).reshape(-1))
    if errors.size == 0:
        raise InputError("no pose errors to plot")
    x = np.concatenate([[0.0], errors])
    recall = np.arange(errors.size + 1) / errors.size
    return x, recall


def plot_cumulative_pose_error(errors_by_method: Mapping[str, np.ndarray], path,
                               max_error: float = MAX_ERROR_DEG, title: str | None = None) -> None:
    """Write the cumulative pose-error curves of ``errors_by_method`` (name -> errors in degrees) to ``path``."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise InputError(f"the pose-error plot is written as .png, got {path}")
    if not errors_by_method:
        raise InputError("no pose errors to plot")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=FIGURE_SIZE)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    for name, errors in errors_by_method.items():
        x, recall = cumulative_curve(errors)
        shown = x <= max_error
        axes.step(np.append(x[shown], max_error), np.append(recall[shown], recall[shown][-1]), where="post",
                  label=f"{name} ({len(x) - 1} pairs)")
    for tau in DEFAULT_THRESHOLDS_DEG:
        axes.axvline(tau, color="0.8", linewidth=0.8, zorder=0)
    axes.set_xlim(0.0, max_error)
    axes.set_ylim(0.0, 1.0)
    axes.set_xlabel("pose error (degrees): max(rotation, translation angle)")
    axes.set_ylabel("fraction of pairs")
    axes.set_title(title or "cumulative pose error")
    axes.legend(loc="lower right", fontsize="small")
    figure.tight_layout()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, dpi=DPI)
    except OSError as error:
        raise InputError(f"cannot write plot {path}: {error.strerror}") from None
