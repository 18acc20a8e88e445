"""The pictures of a synthetic preset in docs/DATA.md: its camera (three frames, 4x) and a
bird's-eye view of one LiDAR scan over the driven path.

    python scripts/synth_pictures.py --preset tunnel --seed 3 --out docs/tunnel
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from dvlo4d.data.synth import SynthSequence  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tunnel")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--out", required=True, help="prefix: writes <out>_image.png and <out>_bev.png")
    args = p.parse_args()
    sim = SynthSequence(args.preset, "00", args.frames, args.seed)
    poses = np.stack([sim.lidar_pose(k) for k in range(args.frames)])
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    bend = int(np.argmax(np.abs(np.diff(yaw[: args.frames - 10])))) + 1  # the sharpest bend's frame
    shown = [args.frames // 4, bend, bend + 5]
    frames = {i: sim.frame(i) for i in shown}
    stack = np.concatenate([frames[i].image for i in shown], 0)
    h, w = stack.shape[:2]
    Image.fromarray(stack).resize((4 * w, 4 * h), Image.NEAREST).save(f"{args.out}_image.png")

    i = bend
    pose = poses[i]
    pts = frames[i].scan[:, :3] @ pose[:3, :3].T + pose[:3, 3]
    pts = pts[np.argsort(pts[:, 2])]  # the walls' upper points drawn over their lower ones
    path = poses[:, :3, 3]
    fig, ax = plt.subplots(figsize=(10, 5), dpi=110)
    sc = ax.scatter(pts[:, 0], pts[:, 1], c=pts[:, 2] - pose[2, 3], s=0.3, cmap="viridis", vmin=-2.0, vmax=4.0)
    ax.plot(path[:, 0], path[:, 1], "r-", lw=1.0, label=f"driven path ({args.frames} frames)")
    ax.plot(*pose[:2, 3], "k^", ms=7, label=f"frame {i}")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (frame 0's LiDAR)")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{args.preset} preset, seed {args.seed}: LiDAR scan of frame {i} from above")
    fig.colorbar(sc, ax=ax, label="height over the sensor [m]")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(f"{args.out}_bev.png")
    print(f"wrote {args.out}_image.png and {args.out}_bev.png")


if __name__ == "__main__":
    main()
