"""``dvlo4d bench registration``: how many optimizer steps the pair path needs to measure motion.

``dvlo4d bench learning`` answers "does the demo learn in 10 minutes"; this one answers "why not",
in about two minutes per curve. A fresh network of the config (``conf/experiment/demo.yaml``
unless ``--config``) is trained on single frame pairs with empty memory banks (the first pair of a
clip: no pose history to lean on) for ``--steps`` optimizer steps of ``data.batch_size`` pairs,
once per pair kind, and scored every ``--every`` steps on fixed pairs of the validation world
(sequence 32, the validation seed of :mod:`dvlo4d.benchmarks.learning`; never the demo's held-out
sequences): the correlation of predicted and true forward motion (LiDAR x) and yaw, and the
normalised RMSE (RMSE / spread of the truth: 1 is no better than predicting the mean) of the
refined pose ``(q_re, t_re)``.

Pair kinds (``--kind``):

* ``moved``: one scan and the same scan moved by a random motion ``M`` (yaw U(+-3 deg),
  x U(+-1.5 m), y U(+-0.3 m)); the current frame's camera projection moves with its points
  (``P M``), as in the augmentation of :mod:`dvlo4d.data.transforms`. Every point has an exact
  counterpart in the other frame, the ground rings and the walls along the road included: the
  easiest pair the architecture can be given, the ceiling of its learning speed.
* ``real``: consecutive frames of the training sequences, played backwards half of the time as in
  the demo (``data.reverse_prob``): the demo's task. The two scans sample the surfaces at different
  points; ground rings and walls along the road look the same whatever the forward motion.
* ``real-moved``: a real pair whose current frame is moved as well, by the motion of a moved pair:
  the real task with every pair turning and shifting as much as a moved pair does (is it the
  size of the motion or the resampling that makes real pairs hard?).

``moved`` is scored on moved validation pairs and on real ones (does what it learns transfer?),
``real`` on real ones. Writes ``<out>/registration.json`` and ``<out>/registration.png``.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

NAME = "registration"
HELP = "steps the pair path needs to measure motion: moved copies of a scan vs real consecutive pairs"
EXAMPLES = (
    "dvlo4d bench registration --steps 300 --out bench_registration",
    "dvlo4d bench registration --kind real --steps 400 model.fusion=none",
    "dvlo4d bench registration --compare a/registration.json b/registration.json --out cmp",
)
KINDS = ("moved", "real", "real-moved")
MAX_YAW_DEG, MAX_X, MAX_Y = 3.0, 1.5, 0.3  # the random motion of a moved pair
VALIDATION_PAIRS = 64


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, default=300, help="optimizer steps per pair kind")
    p.add_argument("--every", type=int, default=50, help="score every this many steps")
    p.add_argument("--kind", nargs="+", choices=KINDS, default=["moved", "real"],
                   help="pair kinds to train on, one curve each")
    p.add_argument("--config", default=None, help="experiment YAML (default: conf/experiment/demo.yaml)")
    p.add_argument("--out", default="bench_registration", help="output folder")
    p.add_argument("--world", default="demo_world", help="folder of the synthetic worlds (as bench learning)")
    p.add_argument("--seed", type=int, default=0, help="seed of the network and of the training pairs")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: trainer.cpu_threads)")
    p.add_argument("--compare", nargs="+", default=None, metavar="JSON",
                   help="plot saved registration.json files together into <out>/compare.png; no training "
                        "(default: train)")
    p.add_argument("overrides", nargs="*", help="dotted key=value config overrides, e.g. optim.lr=1e-3")


# ----------------------------------------------------------------------------- pairs


@dataclass
class Frame:
    """One frame, ready to move: points (N, 3) float32 (LiDAR frame, after the range crop), the
    image (N_c, 3, h, w), its projections (N_c, 3, 4) and image sizes (N_c, 2)."""

    xyz: np.ndarray
    image: torch.Tensor
    lidar_to_image: np.ndarray
    image_size: np.ndarray


@dataclass
class Sequence:
    """Frames of a labelled sequence and ``rel`` (F-1, 4, 4): ``rel[i]`` maps frame i+1 into frame i."""

    frames: list[Frame]
    rel: np.ndarray


def load_sequence(root: Path, seq: str, cfg: Any) -> Sequence:
    """Frames of KITTI-layout sequence ``seq`` under ``root``, through the data config's transform
    (range crop, image scale and padding)."""
    from dvlo4d.data import kitti
    from dvlo4d.data.sources import KittiSource
    from dvlo4d.data.transforms import image_scale_matrix, prepare_image, range_crop, resize_image, scaled_size

    source = KittiSource(kitti.open_sequence(root, seq))
    d = cfg.data
    frames = []
    for i in range(len(source)):
        raw = source.sequence.image(i)
        new = scaled_size(raw.shape[:2], float(d.image_scale))
        image = prepare_image(resize_image(raw, float(d.image_scale)), int(d.image_h), int(d.image_w))
        P = image_scale_matrix(raw.shape[:2], new) @ source.cameras[0].lidar_to_image
        frames.append(Frame(range_crop(source.sequence.scan(i)[:, :3], float(d.crop_radius)), image[None],
                            P[None], np.array([new])))
    return Sequence(frames, source.relative_poses(0, len(source)))


def random_motion(rng: np.random.Generator) -> np.ndarray:
    """(4, 4) a yaw U(+-3 deg) and a translation x U(+-1.5 m), y U(+-0.3 m)."""
    yaw = math.radians(rng.uniform(-MAX_YAW_DEG, MAX_YAW_DEG))
    M = np.eye(4)
    M[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    M[:2, 3] = rng.uniform(-MAX_X, MAX_X), rng.uniform(-MAX_Y, MAX_Y)
    return M


def moved_frame(frame: Frame, M: np.ndarray) -> Frame:
    """``frame`` seen from a sensor moved by ``M``: points ``inv(M) p``, projections ``P M``, so
    that ``M`` maps the moved frame's points back onto the original and every point keeps its pixel."""
    from dvlo4d.data.transforms import apply_transform

    xyz = apply_transform(np.linalg.inv(M), frame.xyz.astype(np.float64)).astype(np.float32)
    return Frame(xyz, frame.image, frame.lidar_to_image @ M, frame.image_size)


def sample_pair(kind: str, sequences: list[Sequence], rng: np.random.Generator,
                reverse_prob: float = 0.5) -> tuple[Frame, Frame, np.ndarray]:
    """(previous, current, target): the target (4, 4) maps the current frame's points into the
    previous frame (docs/INTERFACES.md)."""
    seq = sequences[rng.integers(len(sequences))]
    if kind == "moved":
        frame = seq.frames[rng.integers(len(seq.frames))]
        M = random_motion(rng)
        return frame, moved_frame(frame, M), M
    if kind not in ("real", "real-moved"):
        raise ValueError(f"pair kind must be one of {KINDS}, got {kind!r}")
    i = int(rng.integers(len(seq.rel)))
    prev, cur, T = seq.frames[i], seq.frames[i + 1], seq.rel[i]
    if rng.random() < reverse_prob:
        prev, cur, T = cur, prev, np.linalg.inv(T)
    if kind == "real-moved":
        M = random_motion(rng)
        cur, T = moved_frame(cur, M), T @ M
    return prev, cur, T


def batch_of(pairs: list[tuple[Frame, Frame, np.ndarray]], cfg: Any) -> tuple[tuple, tuple, torch.Tensor]:
    """Network inputs of the previous and current frames ((grid, image, lidar_to_image,
    image_size), batched) and the targets (B, 4, 4)."""
    import torch

    from dvlo4d.data.transforms import project_scan

    d = cfg.data

    def inputs(frames: list[Frame]) -> tuple:
        grids = torch.stack([project_scan(f.xyz, int(d.grid_h), int(d.grid_w), float(d.fov_up_deg),
                                          float(d.fov_down_deg)) for f in frames])
        return (grids, torch.stack([f.image for f in frames]),
                torch.tensor(np.stack([f.lidar_to_image for f in frames]), dtype=torch.float32),
                torch.tensor(np.stack([f.image_size for f in frames]), dtype=torch.int64))

    prev, cur, T = zip(*pairs)
    return inputs(list(prev)), inputs(list(cur)), torch.tensor(np.stack(T), dtype=torch.float32)


# ----------------------------------------------------------------------------- training and scoring


def estimate_pairs(module: Any, prev: tuple, cur: tuple) -> Any:
    """The network's output for batched pairs (:func:`batch_of`), each with empty memory banks."""
    return module.net(prev[0], cur[0], prev[1], cur[1], prev[2], cur[2], prev[3],
                      module.net.init_memory(prev[0].shape[0]))


def pair_scores(pred_x: np.ndarray, true_x: np.ndarray, pred_yaw: np.ndarray, true_yaw: np.ndarray) -> dict:
    """Correlation and normalised RMSE (RMSE / std of the truth) of forward motion and yaw."""
    from dvlo4d.evaluation.probe import correlation

    def nrmse(p: np.ndarray, t: np.ndarray) -> float:
        return float(np.sqrt(np.mean((p - t) ** 2)) / t.std()) if t.std() > 0 else float("nan")

    return {"forward_corr": correlation(pred_x, true_x), "forward_nrmse": nrmse(pred_x, true_x),
            "yaw_corr": correlation(pred_yaw, true_yaw), "yaw_nrmse": nrmse(pred_yaw, true_yaw)}


def score(module: Any, batches: list[tuple[tuple, tuple, torch.Tensor]]) -> dict:
    """:func:`pair_scores` of the refined pose on fixed batches (eval mode, empty banks)."""
    import torch

    from dvlo4d.evaluation.probe import yaw_deg
    from dvlo4d.geometry import quat_to_matrix

    was_training = module.training
    module.eval()
    px, tx, pyaw, tyaw = [], [], [], []
    try:
        for prev, cur, T in batches:
            with torch.no_grad():
                out = estimate_pairs(module, prev, cur)
            px.append(out.t_re[:, 0].numpy())
            tx.append(T[:, 0, 3].numpy())
            pyaw.append(yaw_deg(quat_to_matrix(out.q_re).numpy()))
            tyaw.append(yaw_deg(T[:, :3, :3].numpy()))
    finally:
        module.train(was_training)
    return pair_scores(*(np.concatenate(a) for a in (px, tx, pyaw, tyaw)))


def registration_curve(cfg: Any, kind: str, train: list[Sequence], validation: dict[str, list], steps: int,
                       every: int, seed: int) -> list[dict]:
    """Train a fresh module on ``kind`` pairs for ``steps`` optimizer steps; score the
    ``validation`` batches (name -> batches) at step 0 and every ``every`` steps."""
    import torch

    from dvlo4d.training.lit import DVLO4DModule

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    module = DVLO4DModule(cfg)
    module.train()
    opt = module.configure_optimizers()
    B, reverse = int(cfg.data.batch_size), float(cfg.data.reverse_prob)
    points, train_s = [], 0.0

    def record(step: int, loss: float) -> None:
        points.append({"step": step, "pairs_seen": step * B, "train_s": round(train_s, 2), "loss": loss,
                       **{name: score(module, batches) for name, batches in validation.items()}})

    record(0, float("nan"))
    for step in range(1, steps + 1):
        t0 = time.perf_counter()
        prev, cur, T = batch_of([sample_pair(kind, train, rng, reverse) for _ in range(B)], cfg)
        loss = module._frame_losses(estimate_pairs(module, prev, cur), T).total
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        train_s += time.perf_counter() - t0
        if step % every == 0 or step == steps:
            record(step, loss.item())
    return points


def validation_batches(kind: str, sequences: list[Sequence], cfg: Any, pairs: int = VALIDATION_PAIRS,
                       seed: int = 123) -> list:
    """Fixed batches of ``pairs`` validation pairs of ``kind`` (the same for every curve)."""
    rng = np.random.default_rng(seed)
    B = int(cfg.data.batch_size)
    drawn = [sample_pair(kind, sequences, rng) for _ in range(pairs)]
    return [batch_of(drawn[i:i + B], cfg) for i in range(0, pairs, B)]


def plot(curves: dict[str, list[dict]], path: Path) -> Path:
    """Forward and yaw correlation vs optimizer steps, one line per (training kind, scored kind);
    missing correlations (a constant prediction) are gaps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, key, title in zip(axes, ("forward_corr", "yaw_corr"), ("forward motion", "yaw")):
        for kind, pts in curves.items():
            for scored in (k for k in pts[0] if isinstance(pts[0][k], dict)):
                values = [np.nan if p[scored][key] is None else p[scored][key] for p in pts]
                ax.plot([p["step"] for p in pts], values, marker="o",
                        label=f"trained on {kind}, scored on {scored} pairs")
        ax.axhline(0.0, color="grey", lw=0.8)
        ax.set(xlabel="optimizer steps", ylabel="correlation with the truth", title=title, ylim=(-1, 1))
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def compare(files: list[str], out: Path) -> dict:
    """One plot of saved runs: each curve named by its run's overrides (or its folder) and kind."""
    curves = {}
    for f in files:
        saved = json.loads(Path(f).read_text())
        name = " ".join(saved.get("overrides") or []) or Path(f).parent.name
        curves.update({f"{name} ({kind})": pts for kind, pts in saved["curves"].items()})
    return {"benchmark": NAME, "compare": list(curves), "png": str(plot(curves, out / "compare.png"))}


def run(args: argparse.Namespace) -> dict:
    if args.compare:
        return compare(args.compare, Path(args.out))
    if args.steps < 1 or args.every < 1:
        raise SystemExit("bench registration: --steps and --every must be >= 1")
    import torch

    from dvlo4d.benchmarks.learning import VALIDATION_SEQUENCES, heldout_set
    from dvlo4d.demo import REPO_CONF, DemoPlan, demo_config, make_world

    out = Path(args.out)
    plan = DemoPlan(Path(args.world), seed=0)
    config = args.config or REPO_CONF
    cfg = demo_config(plan, False, list(args.overrides), config=config)
    torch.set_num_threads(int(args.threads or cfg.trainer.cpu_threads))
    make_world(plan, progress=False)
    heldout_set(plan, "validation", progress=False)  # generates the validation world on first use
    train = [load_sequence(plan.kitti_root, s, cfg) for s in plan.train_sequences]
    val = [load_sequence(plan.kitti_root, VALIDATION_SEQUENCES[0], cfg)]
    t0 = time.perf_counter()
    real = {"real": validation_batches("real", val, cfg)}  # built once, shared by every curve
    moved = {"moved": validation_batches("moved", val, cfg), **real} if "moved" in args.kind else real
    curves = {kind: registration_curve(cfg, kind, train, moved if kind == "moved" else real, args.steps,
                                       args.every, args.seed) for kind in args.kind}
    result = {"benchmark": NAME, "config": str(config), "overrides": list(args.overrides), "seed": args.seed,
              "batch_size": int(cfg.data.batch_size), "validation_sequence": VALIDATION_SEQUENCES[0],
              "wall_s": round(time.perf_counter() - t0, 1), "curves": curves}
    out.mkdir(parents=True, exist_ok=True)
    strict = json.loads(json.dumps(result), parse_constant=lambda c: None)  # NaN -> null
    (out / "registration.json").write_text(json.dumps(strict, indent=2))
    return strict | {"png": str(plot(curves, out / "registration.png"))}
