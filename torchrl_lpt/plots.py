"""Figures of a run (matplotlib, Agg backend): learning curve, maze trajectories (paper Fig. 2), latent t-SNE (Fig. 3).

The ``[plots]`` extra (``pip install "torchrl_lpt[plots]"``: matplotlib, scikit-learn for the
t-SNE): this module imports without it, and each figure raises an ``ImportError`` naming the extra.
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ._extras import require

__all__ = ["require_plots", "learning_curve", "maze_trajectories", "latent_tsne", "posterior_z0", "score_intervals",
           "paired_seeds"]


@functools.cache
def _pyplot():
    """``matplotlib.pyplot``, switched to the Agg backend (files only, no display) on first use."""
    matplotlib = require("matplotlib", "plots", "torchrl_lpt.plots")
    matplotlib.use("Agg")
    return require("matplotlib.pyplot", "plots", "torchrl_lpt.plots")


def require_plots() -> None:
    """Raise the ``ImportError`` naming the ``[plots]`` extra now, before a run that ends in figures."""
    _pyplot()
    require("sklearn.manifold", "plots", "the latent t-SNE figure")


def _save(fig, path) -> Path:
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def learning_curve(history: Sequence[dict], path, *, title: str = "") -> Path:
    """Training losses (left) and evaluation score (right) against gradient steps.

    The evaluation panel is drawn only when ``history`` holds evaluations (``--eval-every``
    in the example); without them the figure is the training panel alone.

    Args:
        history: :attr:`~torchrl_lpt.train.TrainResult.history` (dicts with ``step`` and metrics).
    """
    plt = _pyplot()
    evals = []
    for key in ("eval/normalized_score", "eval/return_mean"):
        evals = [(h["step"], h[key]) for h in history if key in h]
        if evals:
            break
    fig, axes = plt.subplots(1, 2 if evals else 1, figsize=(10, 3.6) if evals else (5.5, 3.6), squeeze=False)
    ax_l = axes[0, 0]
    for key, label in (("train/loss_action", "loss_action"), ("train/loss_return", "loss_return"),
                       ("train/return_error", "|r(z) - y|")):
        pts = [(h["step"], h[key]) for h in history if key in h]
        if pts:
            ax_l.plot(*zip(*pts), label=label)
    ax_l.set_xlabel("gradient step")
    ax_l.set_yscale("symlog", linthresh=1e-2)
    ax_l.legend()
    ax_l.set_title("training")
    if evals:
        ax_r = axes[0, 1]
        ax_r.plot(*zip(*evals), marker="o", label=key.split("/")[1])
        ax_r.set_xlabel("gradient step")
        ax_r.set_title("evaluation")
        ax_r.legend()
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def _draw_maze(ax, maze_name: str) -> np.ndarray:
    """Walls as grey squares, the goal as a star; returns the goal ``[2]``."""
    plt = _pyplot()
    from .envs.pointmaze import make_pointmaze_env, maze_task

    maze = make_pointmaze_env(maze_name, eval=True).unwrapped.maze
    size = maze.maze_size_scaling
    for r, row in enumerate(maze.maze_map):
        for c, cell in enumerate(row):
            if cell == 1:
                x, y = maze.cell_rowcol_to_xy(np.array([r, c]))
                ax.add_patch(plt.Rectangle((x - size / 2, y - size / 2), size, size, color="0.75"))
    goal = maze.cell_rowcol_to_xy(np.array(maze_task(maze_name).goal_cell))
    ax.plot(*goal, marker="*", color="gold", markersize=18, markeredgecolor="k", zorder=5)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.autoscale_view()
    return goal


def maze_trajectories(maze_name: str, train_xy: Sequence[np.ndarray], rollout_xy: Sequence[np.ndarray], path, *,
                      titles=("training data", "LPT")) -> Path:
    """Paper Fig. 2: training trajectories (left) vs LPT rollouts (right) in the maze.

    Args:
        train_xy, rollout_xy: lists of ``[T_i, 2]`` point positions.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5))
    for ax, paths, title in zip(axes, (train_xy, rollout_xy), titles):
        _draw_maze(ax, maze_name)
        colors = plt.cm.viridis(np.linspace(0, 1, max(len(paths), 1)))
        for xy, col in zip(paths, colors):
            xy = np.asarray(xy)
            ax.plot(xy[:, 0], xy[:, 1], color=col, lw=1.2)
            ax.plot(xy[0, 0], xy[0, 1], "o", color=col, ms=4)
        ax.set_title(title)
    return _save(fig, path)


@torch.no_grad()
def posterior_z0(loss, batch) -> torch.Tensor:
    """``z0 ~ p(z0 | tau, y)`` for a batch of trajectories (a fresh chain from noise), ``[B, *latent_shape]``."""
    b = batch.exclude("z0_chain", "z0_chain_valid")
    with torch.enable_grad():
        return loss.sample_posterior(b).z0


def latent_tsne(z0_train, z0_plan, z_train, z_plan, path, *, train_returns=None, seed: int = 0) -> Path:
    """Paper Fig. 3: t-SNE of training-posterior ``z0`` vs planned ``z0`` (left) and of ``z = U(z0)`` (right)."""
    TSNE = require("sklearn.manifold", "plots", "the latent t-SNE figure").TSNE
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for ax, (a, b), title in zip(axes, ((z0_train, z0_plan), (z_train, z_plan)), ("z0", "z = U(z0)")):
        a = np.asarray(torch.as_tensor(a).flatten(1))
        b = np.asarray(torch.as_tensor(b).flatten(1))
        both = np.concatenate([a, b])
        perplexity = max(2.0, min(30.0, (len(both) - 1) / 3))
        emb = TSNE(n_components=2, perplexity=perplexity, random_state=seed, init="pca").fit_transform(both)
        c = None if train_returns is None else np.asarray(train_returns)
        sc = ax.scatter(emb[: len(a), 0], emb[: len(a), 1], c=c, s=8, cmap="viridis", label="training posterior")
        ax.scatter(emb[len(a):, 0], emb[len(a):, 1], marker="x", color="red", s=30, label="planned p(z0|y)")
        ax.set_title(title)
        ax.legend(loc="best", fontsize=8)
        if c is not None:
            fig.colorbar(sc, ax=ax, label="return y")
    return _save(fig, path)


def score_intervals(methods: Sequence[str], per_seed_scores: Sequence[Sequence[float]],
                    intervals: Sequence[tuple[float, float]], path, *, title: str = "",
                    xlabel: str = "normalized score") -> Path:
    """Each method's seeds (dots), their mean (bar) and a 95 % interval of the mean (whisker), one row a method."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 0.5 * len(methods) + 1.2))
    rows = np.arange(len(methods))[::-1]
    for row, scores, (lo, hi) in zip(rows, per_seed_scores, intervals):
        scores = np.asarray(scores, dtype=float)
        ax.barh(row, scores.mean(), color="#9ecae1", height=0.6)
        if lo == lo and hi == hi:  # one seed: no interval
            ax.plot([lo, hi], [row, row], color="black", lw=1.5)
            ax.plot([lo, lo, hi, hi], [row - 0.15, row + 0.15, row - 0.15, row + 0.15], "|", color="black")
        ax.plot(scores, np.full(len(scores), row), "o", color="#08519c", ms=4)
    ax.set_yticks(rows, methods)
    ax.axvline(0, color="grey", lw=0.8)
    ax.set_xlabel(xlabel)
    ax.set_title((title + "\n" if title else "") + "bar: mean over seeds; line: 95 % bootstrap CI; dots: seeds",
                 fontsize=9)
    return _save(fig, path)


def paired_seeds(panels: dict, labels: tuple[str, str], path, *, title: str = "") -> Path:
    """One panel per metric: each seed a line from its value under ``labels[0]`` to its value under
    ``labels[1]`` (paired by seed), and the mean over seeds as a thick line.

    ``panels``: ``{metric name: (values under labels[0], values under labels[1])}``, one value a seed.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.4), squeeze=False)
    for ax, (name, (low, high)) in zip(axes[0], panels.items()):
        low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
        if low.shape != high.shape:
            raise ValueError(f"{name}: {len(low)} values under {labels[0]!r} but {len(high)} under {labels[1]!r}")
        for a, b in zip(low, high):
            ax.plot([0, 1], [a, b], "o-", color="#9ecae1", ms=4)
        ax.plot([0, 1], [low.mean(), high.mean()], "s-", color="#08519c", lw=2.5)
        ax.set_xticks([0, 1], labels)
        ax.set_xlim(-0.3, 1.3)
        ax.set_title(name, fontsize=10)
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, path)
