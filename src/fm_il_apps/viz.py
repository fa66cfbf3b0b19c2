"""Draw one observation's point cloud in every candidate frame side by side (the paper's frame figure)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fm_il import se3  # noqa: E402

CLASS_COLOURS = np.array(
    [[0.85, 0.1, 0.1], [0.2, 0.4, 0.9], [0.1, 0.7, 0.3], [0.9, 0.6, 0.1], [0.6, 0.2, 0.8]]
)
UNLABELLED_COLOUR = np.array([0.6, 0.6, 0.6])


def _segment_colours(cloud: np.ndarray, n_classes: int) -> np.ndarray:
    onehot = cloud[:, 6 : 6 + n_classes]
    colours = np.tile(UNLABELLED_COLOUR, (len(cloud), 1))
    labelled = onehot.sum(1) > 0
    colours[labelled] = CLASS_COLOURS[onehot[labelled].argmax(1) % len(CLASS_COLOURS)]
    return colours


def plot_frames(
    cloud: np.ndarray,
    poses: dict[str, np.ndarray],
    class_names: tuple[str, ...],
    path: str | Path,
    goal: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """``cloud`` (N, 6 + K) in the capture frame; ``poses`` name -> 7-vector in the capture frame."""
    frames = list(poses)
    fig = plt.figure(figsize=(4.2 * len(frames), 4.6))
    colours = _segment_colours(cloud, len(class_names))
    axis_len = 0.08
    for i, name in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), i + 1, projection="3d")
        xyz = se3.points_to_frame(cloud[:, :3].astype(np.float64), poses[name].astype(np.float64))
        ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], c=colours, s=2, depthshade=False)
        # Every candidate frame's axes, as seen from this frame (this frame's own axes sit at the origin).
        for other, pose in poses.items():
            rel = se3.compose(se3.invert(se3.pose_to_matrix(poses[name])), se3.pose_to_matrix(pose))
            origin = rel[:3, 3]
            for k, c in enumerate("rgb"):
                tip = origin + axis_len * rel[:3, k]
                ax.plot(*zip(origin, tip, strict=True), color=c, linewidth=2.5 if other == name else 1.2)
            ax.text(*origin, other, fontsize=7)
        if goal is not None:
            g = se3.points_to_frame(goal[None].astype(np.float64), poses[name].astype(np.float64))[0]
            ax.scatter(*g, marker="*", s=80, c="gold", edgecolors="k")
        lo, hi = xyz.min(0), xyz.max(0)
        centre, half = (lo + hi) / 2, (hi - lo).max() / 2 + 0.02
        ax.set(xlim=(centre[0] - half, centre[0] + half), ylim=(centre[1] - half, centre[1] + half),
               zlim=(centre[2] - half, centre[2] + half), xlabel="x", ylabel="y", zlabel="z")  # fmt: skip
        ax.set_title(f"{name} frame", fontsize=11)
        ax.view_init(elev=25, azim=-60)
    handles = [plt.Line2D([], [], marker="o", ls="", color=CLASS_COLOURS[k]) for k in range(len(class_names))]
    fig.legend(handles, class_names, loc="lower center", ncol=len(class_names))
    fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def video_frame_strip(
    video: str | Path, out: str | Path, n_frames: int = 6, title: str | None = None
) -> Path:
    """A PNG of ``n_frames`` evenly spaced frames of an episode video (what ``lerobot-eval`` records), so
    a rollout can be looked at without a video player. Decoded with PyAV, LeRobot's video backend."""
    import av

    with av.open(str(video)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    if not frames:
        raise ValueError(f"{video} has no video frames")
    picks = np.linspace(0, len(frames) - 1, min(n_frames, len(frames))).round().astype(int)
    fig, axes = plt.subplots(1, len(picks), figsize=(2.4 * len(picks), 2.6))
    for ax, i in zip(np.atleast_1d(axes), picks, strict=True):
        ax.imshow(frames[i])
        ax.set_title(f"step {i}", fontsize=9)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
