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

__all__ = ["require_plots", "learning_curve", "maze_trajectories", "pointmaze_layout", "latent_tsne", "posterior_z0", "score_intervals",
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


def _save(fig, path, layout: bool = True) -> Path:
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if layout:
        fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def learning_curve(history: Sequence[dict], path, *, title: str = "") -> Path:
    """Training losses against gradient steps: the action loss, and the return loss with the return head's
    error on an axis of their own (their scales differ by orders of magnitude); the evaluation score in a
    third panel when ``history`` holds evaluations (``--eval-every`` in the example).

    Args:
        history: :attr:`~torchrl_lpt.train.TrainResult.history` (dicts with ``step`` and metrics; training
            metrics every ``log_every`` steps).
    """
    plt = _pyplot()

    def series(key):
        return [(h["step"], h[key]) for h in history if key in h]

    evals, eval_key = [], None
    for eval_key in ("eval/normalized_score", "eval/return_mean"):
        evals = series(eval_key)
        if evals:
            break
    n = 3 if evals else 2
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 3.6), squeeze=False)
    ax_a, ax_r = axes[0, 0], axes[0, 1]
    pts = series("train/loss_action")
    if pts:
        ax_a.plot(*zip(*pts), marker="." if len(pts) < 30 else None, color="C0")
    ax_a.set(xlabel="gradient step", ylabel="action loss (-log p(a | s, z), per step)",
             title="generator: lower is better")
    pts = series("train/loss_return")
    if pts:
        ax_r.plot(*zip(*pts), color="C1", label="return loss")
    ax_r.set(xlabel="gradient step", ylabel="return loss (-log p(y | z))", title="return head")
    ax_r.tick_params(axis="y", colors="C1")
    err = series("train/return_error")
    if err:
        ax_e = ax_r.twinx()
        ax_e.plot(*zip(*err), color="C2", ls="--", label="|r(z) - y|")
        ax_e.set_ylabel("|r(z) - y|, return units", color="C2")
        ax_e.tick_params(axis="y", colors="C2")
        lines = ax_r.get_lines() + ax_e.get_lines()
        ax_r.legend(lines, [ln.get_label() for ln in lines], fontsize=8, loc="upper right")
    if evals:
        ax_v = axes[0, 2]
        ax_v.plot(*zip(*evals), marker="o")
        ax_v.set(xlabel="gradient step", ylabel=eval_key.split("/")[1].replace("_", " "), title="evaluation")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def pointmaze_layout(maze_name: str):
    """The gymnasium-robotics ``Maze`` of one of the package's mazes (``maze2d-umaze``, ...), and its goal ``[2]``."""
    from .envs.pointmaze import make_pointmaze_env, maze_task

    maze = make_pointmaze_env(maze_name, eval=True).unwrapped.maze
    return maze, maze.cell_rowcol_to_xy(np.array(maze_task(maze_name).goal_cell))


def _goal_cells(maze) -> list[np.ndarray]:
    """The fixed goal cells of a maze map (``"g"`` / ``"G"``), as ``[2]`` positions; none when goals are drawn
    per episode."""
    return [maze.cell_rowcol_to_xy(np.array([r, c])) for r, row in enumerate(maze.maze_map)
            for c, cell in enumerate(row) if isinstance(cell, str) and cell.lower() == "g"]


def _draw_maze(ax, maze, goals) -> None:
    """Walls as grey squares, the goals as stars."""
    plt = _pyplot()
    size = maze.maze_size_scaling
    for r, row in enumerate(maze.maze_map):
        for c, cell in enumerate(row):
            if cell == 1:
                x, y = maze.cell_rowcol_to_xy(np.array([r, c]))
                ax.add_patch(plt.Rectangle((x - size / 2, y - size / 2), size, size, color="0.75"))
    for goal in goals:
        ax.plot(*goal, marker="*", color="gold", markersize=18, markeredgecolor="k", zorder=5)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.autoscale_view()


def maze_trajectories(maze, train_xy: Sequence[np.ndarray], rollout_xy: Sequence[np.ndarray], path, *,
                      titles=("training data", "LPT"), goal=None) -> Path:
    """Paper Fig. 2: training trajectories (left) vs LPT rollouts (right) in the maze, with a legend.

    Args:
        maze: the name of one of the package's mazes (``"maze2d-umaze"``), or any PointMaze's gymnasium-robotics
            ``Maze`` (``env.unwrapped.maze``: a Minari PointMaze dataset's env, a custom ``maze_map``).
        train_xy, rollout_xy: lists of ``[T_i, 2]`` point positions.

    Keyword Args:
        goal: ``[2]``, the goal to mark (default: our maze's goal, or the map's ``"g"`` cells).
    """
    plt = _pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    if isinstance(maze, str):
        maze, our_goal = pointmaze_layout(maze)
        goal = our_goal if goal is None else goal
    goals = _goal_cells(maze) if goal is None else [np.asarray(goal)]
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.9))
    for ax, paths, title in zip(axes, (train_xy, rollout_xy), titles):
        _draw_maze(ax, maze, goals)
        colors = plt.cm.viridis(np.linspace(0, 1, max(len(paths), 1)))
        for xy, col in zip(paths, colors):
            xy = np.asarray(xy)
            ax.plot(xy[:, 0], xy[:, 1], color=col, lw=1.2)
            ax.plot(xy[0, 0], xy[0, 1], "o", color=col, ms=4)
        ax.set_title(title, fontsize=10)
    handles = [Line2D([], [], color=plt.cm.viridis(0.5), lw=1.2, label="a trajectory (one colour each)"),
               Line2D([], [], color=plt.cm.viridis(0.5), marker="o", ls="", ms=4, label="its start"),
               Patch(color="0.75", label="wall")]
    if goals:
        handles.append(Line2D([], [], marker="*", color="gold", markeredgecolor="k", ls="", ms=12, label="goal"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.subplots_adjust(left=0.02, right=0.98, top=0.92, bottom=0.09, wspace=0.06)  # room for titles and legend
    return _save(fig, path, layout=False)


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
            fig.colorbar(sc, ax=ax, label="return y of the trajectory")
    fig.suptitle("Plans (x) against the plans inferred for training trajectories (dots). Look for the x's among the "
                 "high-return dots:\nthere planning for y finds the plans of trajectories that reached y; x's apart "
                 "from every dot are plans the generator never saw.", fontsize=9)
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
