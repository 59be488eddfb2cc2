"""The study's qualitative figures from a store (``autoil plot`` and the run report draw them):
each episode's initial object position, human demonstrations and successful autonomous rollouts
superimposed, and the end-effector paths of each data source. An episode is a success by its
newest tag (any detector), else by the simulator's ground truth; a root is a store root (index,
tags) or any folder of episode files."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

GROUPS = ("human", "autonomous success", "autonomous failure")
STYLE = {
    "human": ("tab:blue", "o"),
    "autonomous success": ("tab:green", "^"),
    "autonomous failure": ("tab:red", "x"),
}


@dataclass(frozen=True)
class Sample:
    """What the figures need of one episode."""

    task: str
    group: str
    object_xy: np.ndarray | None
    """(2,) initial object position, metres."""
    eef_path: np.ndarray | None
    """(n,3) end-effector positions, metres."""


def _newest_labels(root: Path) -> dict[str, str]:
    from success.store_root import StoreRoot

    try:
        return {t.episode_id: t.label for t in StoreRoot(root).tags()}  # oldest first: newest wins
    except FileNotFoundError:
        return {}


def _group(source: str, label: str | None, env_success: bool | None) -> str | None:
    if source == "human":
        return "human"
    if source != "autonomous":
        return None
    ok = label == "success" if label in ("success", "failure") else bool(env_success)
    return "autonomous success" if ok else "autonomous failure"


def load_samples(root: Path, task: str | None = None) -> list[Sample]:
    """One :class:`Sample` per readable episode of ``root`` (store root or folder of files)."""
    from episodes.format import EpisodeFileError, read_episode

    labels = _newest_labels(root)
    base = root / "episodes" if (root / "episodes").is_dir() else root
    out = []
    for path in sorted(base.rglob("*.mcap")):
        try:
            ep = read_episode(path)
        except EpisodeFileError:
            continue
        m = ep.meta
        group = _group(m.source, labels.get(m.episode_id), m.env_success)
        if group is None or (task is not None and m.task != task) or m.n_steps == 0:
            continue
        obj = ep.steps.obs.get("object")
        eef = ep.steps.obs.get("robot0_eef_pos")
        out.append(
            Sample(
                m.task,
                group,
                None if obj is None or obj.shape[1] < 3 else obj[0, :2].astype(float),
                None if eef is None else eef.astype(float),
            )
        )
    return out


def _tasks(samples: list[Sample]) -> list[str]:
    return sorted({s.task for s in samples})


def plot_initial_states(samples: list[Sample], out: Path, failures: bool = False) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = _tasks(samples)
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 5), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for group in GROUPS:
            if group == "autonomous failure" and not failures:
                continue
            xy = np.array(
                [
                    s.object_xy
                    for s in samples
                    if s.task == task and s.group == group and s.object_xy is not None
                ]
            )
            if not len(xy):
                continue
            color, marker = STYLE[group]
            ax.scatter(
                xy[:, 0],
                xy[:, 1],
                c=color,
                marker=marker,
                s=36,
                alpha=0.75,
                label=f"{group} (n={len(xy)})",
                edgecolors="none" if marker != "x" else None,
            )
        ax.set_title(f"{task}: initial object positions (top view)")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_trajectories(samples: list[Sample], out: Path, max_episodes: int = 40) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = _tasks(samples)
    groups = [g for g in GROUPS if any(s.group == g for s in samples)]
    fig = plt.figure(figsize=(5 * len(groups), 4.6 * len(tasks)))
    for row, task in enumerate(tasks):
        paths_all = [s.eef_path for s in samples if s.task == task and s.eef_path is not None]
        lo = np.min([p.min(0) for p in paths_all], 0) if paths_all else np.zeros(3)
        hi = np.max([p.max(0) for p in paths_all], 0) if paths_all else np.ones(3)
        for col, group in enumerate(groups):
            ax = fig.add_subplot(
                len(tasks), len(groups), row * len(groups) + col + 1, projection="3d"
            )
            paths = [
                s.eef_path
                for s in samples
                if s.task == task and s.group == group and s.eef_path is not None
            ][:max_episodes]
            color, _ = STYLE[group]
            for p in paths:
                ax.plot(p[:, 0], p[:, 1], p[:, 2], color=color, alpha=0.45, linewidth=1.0)
                ax.scatter(*p[0], color="black", s=6)
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_zlim(lo[2], hi[2])
            ax.set_title(f"{task}: {group} (n={len(paths)})", fontsize=10)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            ax.set_zlabel("z (m)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
