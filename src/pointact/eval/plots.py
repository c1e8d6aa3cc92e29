"""Result plots (success bar charts with confidence intervals) and rollout videos."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pointact.registry import require_extra

logger = logging.getLogger(__name__)

__all__ = ["pyplot", "save_figure", "save_success_chart", "save_video"]


def pyplot():
    """``matplotlib.pyplot`` on the headless Agg backend (clear error without the ``viz`` extra)."""
    require_extra("matplotlib", "viz", "plots (matplotlib)").use("Agg")
    return require_extra("matplotlib.pyplot", "viz", "plots (matplotlib)")


def save_success_chart(
    results: Mapping[str, Mapping[str, Mapping[str, float]]],
    path: str | Path,
    title: str = "Meta-World success rate (95% Wilson CI)",
) -> Path:
    """Grouped bar chart of success rates with asymmetric CI error bars; returns the PNG path.

    ``results[method][task] = {"rate", "ci_low", "ci_high", "trials"}`` (one method for a plain
    evaluation, several for an ablation). Tasks appear in the order of the first method, plus
    ``"mean"`` if present.
    """
    plt = pyplot()
    methods = list(results)
    if not methods:
        raise ValueError("save_success_chart needs at least one method's results")
    tasks = list(results[methods[0]])
    width = 0.8 / len(methods)
    x = np.arange(len(tasks), dtype=np.float64)
    # wide enough for the labels, at most 28 in (a 50-task chart stays readable at full width)
    width_in = min(28.0, max(6.0, 1.1 * len(tasks) * max(1, len(methods)) ** 0.5 + 2))
    fig, ax = plt.subplots(figsize=(width_in, 4.2))
    for i, method in enumerate(methods):
        rows = [results[method].get(t) for t in tasks]
        rate = np.array([r["rate"] if r else np.nan for r in rows])
        low = np.array([r["rate"] - r["ci_low"] if r else 0.0 for r in rows])
        high = np.array([r["ci_high"] - r["rate"] if r else 0.0 for r in rows])
        pos = x - 0.4 + width * (i + 0.5)
        bars = ax.bar(pos, 100 * rate, width, yerr=100 * np.stack([low, high]), capsize=3,
                      label=method if len(methods) > 1 else None)
        for b, r in zip(bars, rate):
            if np.isfinite(r):
                ax.text(b.get_x() + b.get_width() / 2, 2, f"{100 * r:.0f}", ha="center", va="bottom",
                        fontsize=7, color="white")
    ax.set_xticks(x)
    ax.set_xticklabels(tasks, rotation=25, ha="right", fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success rate (%)")
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    if len(methods) > 1:
        ax.legend(fontsize=8, loc="lower right")
    return save_figure(fig, path)


def save_figure(fig: Any, path: str | Path, dpi: int = 120) -> Path:
    """Lay out, write (parent folders made) and close a matplotlib figure; returns ``path``."""
    plt = pyplot()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def save_video(frames: Sequence[np.ndarray], path: str | Path, fps: float = 20.0) -> Path:
    """Write RGB frames ``(H, W, 3) uint8`` as a GIF (``.gif``) or MP4 (``.mp4``, needs ffmpeg)."""
    imageio = require_extra("imageio.v2", "viz", "videos (imageio)")
    if len(frames) == 0:
        raise ValueError("save_video needs at least one frame")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = [np.asarray(f, dtype=np.uint8) for f in frames]
    if path.suffix == ".gif":
        imageio.mimsave(path, arr, duration=1.0 / fps, loop=0)
    elif path.suffix == ".mp4":
        imageio.mimsave(path, arr, fps=fps, macro_block_size=1)
    else:
        raise ValueError(f"video path must end in .gif or .mp4, got {path.name}")
    return path
