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
``real`` on real ones. Each score also gives the pose of every level (``levels``: coarsest first,
as ``DVLO4DOutput.q``/``t``), so a curve says which level registers. Writes
``<out>/registration.json`` and ``<out>/registration.png``.

Worlds (``--preset``): ``tiny`` is the demo's world (``--world demo_world``, sequences 00-03,
validation sequence 32 of seed 2000); ``kitti`` a KITTI-size one (64 beams, 1241 x 376 images,
the sizes ``conf/experiment/kitti_paper.yaml`` expects) under ``--world`` with training sequences
00-03 of ``--frames`` frames (seed 0) and validation sequence 32 (100 frames, seed 2000),
generated on first use; its frames are read from disk when drawn (a small cache), since a
KITTI-size frame is 6 MB once its image is padded.

Long curves (``--checkpoint-every K``): every K steps the network, the Adam state, the random
generators and the curve so far go to ``<out>/state_<kind>.pt`` and the partial JSON is written;
``--resume`` continues from there to ``--steps`` (a curve that has reached ``--steps`` is kept as
it is), so a paper-size curve can grow over several sessions. The config, overrides, seed and
world of a resumed curve must match the saved ones.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from collections import OrderedDict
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
    "dvlo4d bench registration --preset kitti --world kitti_world --config conf/experiment/kitti_paper.yaml "
    "--kind real --steps 2 --every 1 --validation-pairs 4 data.batch_size=1 trainer.accelerator=cpu",
    "dvlo4d bench registration --preset kitti --kind real --steps 1000 --every 100 --checkpoint-every 25 --resume "
    "--config conf/experiment/kitti_paper.yaml --out reg_paper data.batch_size=1 trainer.accelerator=cpu",
)
PRESETS = ("tiny", "kitti")
KITTI_TRAIN, KITTI_VALIDATION_SEED = ["00", "01", "02", "03"], 2000
# validation sequences of the kitti preset (seed 2000) and their frames: 32 (boulevard) varies its
# speed on a straight road, 33 (urban) turns (|yaw| > 0.5 deg in 15 % of its pairs); pairs are drawn
# from both, so that forward motion and yaw both have a spread to correlate with
KITTI_VALIDATION = ["32:100", "33:120"]
FRAME_CACHE = 48  # KITTI-size frames kept in memory per process
KINDS = ("moved", "real", "real-moved")
MAX_YAW_DEG, MAX_X, MAX_Y = 3.0, 1.5, 0.3  # the random motion of a moved pair
VALIDATION_PAIRS = 64
PROBE_PAIRS = 8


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
    p.add_argument("--preset", choices=PRESETS, default="tiny",
                   help="world: the demo's tiny one or a KITTI-size one (64 beams, 1241 x 376 images)")
    p.add_argument("--frames", type=int, default=200, help="frames per training sequence of the kitti preset")
    p.add_argument("--train-sequences", nargs="+", default=KITTI_TRAIN, metavar="ID",
                   help="training sequences of the kitti preset (seed 0)")
    p.add_argument("--validation-sequences", nargs="+", default=KITTI_VALIDATION, metavar="ID:FRAMES",
                   help="validation sequences of the kitti preset (seed 2000) and their frames")
    p.add_argument("--validation-pairs", type=int, default=VALIDATION_PAIRS,
                   help="fixed validation pairs scored at every point")
    p.add_argument("--checkpoint-every", type=int, default=0,
                   help="save <out>/state_<kind>.pt and the partial JSON every this many steps (0: never)")
    p.add_argument("--resume", action="store_true",
                   help="continue each curve from <out>/state_<kind>.pt when it is there (default: start afresh)")
    p.add_argument("--probe", action="store_true",
                   help="no training: probe the saved states of --out (identical, normal and reversed validation "
                        "pairs, per level) into <out>/probe.json")
    p.add_argument("--probe-pairs", type=int, default=PROBE_PAIRS, help="validation pairs per --probe")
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
    """Frames of a labelled sequence and ``rel`` (F-1, 4, 4): ``rel[i]`` maps frame i+1 into frame i.
    ``frames`` is a list, or a :class:`LazyFrames` that reads them when asked."""

    frames: Any
    rel: np.ndarray


def _frame_reader(root: Path, seq: str, cfg: Any):
    """(number of frames, frame i -> :class:`Frame`, relative poses) of KITTI-layout sequence
    ``seq``, through the data config's transform (range crop, image scale and padding)."""
    from dvlo4d.data import kitti
    from dvlo4d.data.sources import KittiSource
    from dvlo4d.data.transforms import image_scale_matrix, prepare_image, range_crop, resize_image, scaled_size

    source = KittiSource(kitti.open_sequence(root, seq))
    d = cfg.data

    def read(i: int) -> Frame:
        raw = source.sequence.image(i)
        new = scaled_size(raw.shape[:2], float(d.image_scale))
        image = prepare_image(resize_image(raw, float(d.image_scale)), int(d.image_h), int(d.image_w))
        P = image_scale_matrix(raw.shape[:2], new) @ source.cameras[0].lidar_to_image
        return Frame(range_crop(source.sequence.scan(i)[:, :3], float(d.crop_radius)), image[None],
                     P[None], np.array([new]))

    return len(source), read, source.relative_poses(0, len(source))


class LazyFrames:
    """A sequence's frames read from disk when indexed, the ``cache`` most recent kept (the same
    object while cached)."""

    def __init__(self, count: int, read: Any, cache: int = FRAME_CACHE):
        self._count, self._read, self._cache, self._kept = count, read, cache, OrderedDict()

    def __len__(self) -> int:
        return self._count

    def __getitem__(self, i: int) -> Frame:
        i = int(i)
        if not -self._count <= i < self._count:
            raise IndexError(i)
        i %= self._count
        if i in self._kept:
            self._kept.move_to_end(i)
            return self._kept[i]
        frame = self._kept[i] = self._read(i)
        if len(self._kept) > self._cache:
            self._kept.popitem(last=False)
        return frame

    def __iter__(self):
        return (self[i] for i in range(self._count))


def load_sequence(root: Path, seq: str, cfg: Any, lazy: bool = False) -> Sequence:
    """Frames of KITTI-layout sequence ``seq`` under ``root``, through the data config's transform
    (range crop, image scale and padding); ``lazy``: read each frame when drawn (:class:`LazyFrames`)."""
    count, read, rel = _frame_reader(root, seq, cfg)
    return Sequence(LazyFrames(count, read) if lazy else [read(i) for i in range(count)], rel)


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
    """:func:`pair_scores` of the refined pose on fixed batches (eval mode, empty banks), and under
    ``levels`` those of each level's pose (``l3`` ... ``l0``, coarsest first)."""
    import torch

    from dvlo4d.evaluation.probe import yaw_deg
    from dvlo4d.geometry import quat_to_matrix

    was_training = module.training
    module.eval()
    px, tx, pyaw, tyaw, lx, lyaw = [], [], [], [], [], []
    try:
        for prev, cur, T in batches:
            with torch.no_grad():
                out = estimate_pairs(module, prev, cur)
            px.append(out.t_re[:, 0].numpy())
            tx.append(T[:, 0, 3].numpy())
            pyaw.append(yaw_deg(quat_to_matrix(out.q_re).numpy()))
            tyaw.append(yaw_deg(T[:, :3, :3].numpy()))
            lx.append([t[:, 0].numpy() for t in out.t])
            lyaw.append([yaw_deg(quat_to_matrix(q).numpy()) for q in out.q])
    finally:
        module.train(was_training)
    truth = [np.concatenate(a) for a in (tx, tyaw)]
    levels = len(lx[0])
    per_level = {f"l{levels - 1 - l}": pair_scores(np.concatenate([b[l] for b in lx]), truth[0],
                                                   np.concatenate([b[l] for b in lyaw]), truth[1])
                 for l in range(levels)}
    return pair_scores(np.concatenate(px), truth[0], np.concatenate(pyaw), truth[1]) | {"levels": per_level}


def _set_threads(n: Any) -> None:
    """torch intra-op threads: ``n`` > 0, else torch's own choice (``trainer.cpu_threads: 0``)."""
    import torch

    if int(n or 0) > 0:
        torch.set_num_threads(int(n))


def _save_state(path: Path, module: Any, opt: Any, rng: np.random.Generator, step: int, train_s: float,
                wall_s: float, points: list[dict], meta: dict) -> None:
    """Everything a curve needs to go on (written to a temporary file, then renamed)."""
    import torch

    tmp = path.with_name(path.name + ".tmp")
    torch.save({"step": step, "train_s": train_s, "wall_s": wall_s, "points": json.dumps(points),
                "meta": json.dumps(meta, sort_keys=True), "rng": json.dumps(rng.bit_generator.state),
                "torch_rng": torch.get_rng_state(), "net": module.state_dict(), "opt": opt.state_dict()}, tmp)
    tmp.replace(path)


def _load_state(path: Path, meta: dict) -> dict:
    import torch

    state = torch.load(path, map_location="cpu", weights_only=True)
    saved = json.loads(state["meta"])
    if saved != json.loads(json.dumps(meta, sort_keys=True)):
        diff = sorted(k for k in set(saved) | set(meta) if saved.get(k) != meta.get(k))
        raise SystemExit(f"bench registration --resume: {path} was saved by another run (differs in {', '.join(diff)}); "
                         "use another --out or drop --resume")
    return state


def registration_curve(cfg: Any, kind: str, train: list[Sequence], validation: dict[str, list], steps: int,
                       every: int, seed: int, state_path: Path | None = None, checkpoint_every: int = 0,
                       resume: bool = False, meta: dict | None = None, on_save: Any = None) -> list[dict]:
    """Train a fresh module on ``kind`` pairs for ``steps`` optimizer steps; score the
    ``validation`` batches (name -> batches) at step 0 and every ``every`` steps.

    With ``state_path`` and ``checkpoint_every`` > 0 the state is saved every ``checkpoint_every``
    steps and at the last one, then ``on_save(points)`` is called; ``resume`` continues from a
    saved state (``meta`` must match the saved one)."""
    import torch

    from dvlo4d.training.lit import DVLO4DModule

    meta = {"kind": kind, "seed": seed, **(meta or {})}
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    module = DVLO4DModule(cfg)
    module.train()
    opt = module.configure_optimizers()
    B, reverse = int(cfg.data.batch_size), float(cfg.data.reverse_prob)
    points, train_s, wall_s, start = [], 0.0, 0.0, 1
    saving = state_path is not None and checkpoint_every > 0
    if resume and state_path is not None and state_path.is_file():
        state = _load_state(state_path, meta)
        module.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        rng.bit_generator.state = json.loads(state["rng"])
        torch.set_rng_state(state["torch_rng"])
        points, train_s, wall_s = json.loads(state["points"]), float(state["train_s"]), float(state["wall_s"])
        start = int(state["step"]) + 1
        print(f"[bench registration] {kind}: resumed at step {start - 1} from {state_path}", file=sys.stderr, flush=True)
    wall0 = time.perf_counter() - wall_s

    def record(step: int, loss: float) -> None:
        scores = {name: score(module, batches) for name, batches in validation.items()}
        points.append({"step": step, "pairs_seen": step * B, "train_s": round(train_s, 2),
                       "pairs_per_s": round(step * B / train_s, 4) if train_s > 0 else None, "loss": loss,
                       **scores, "wall_s": round(time.perf_counter() - wall0, 1)})
        shown = " ".join(f"{n} fwd {v['forward_corr'] if v['forward_corr'] is None else round(v['forward_corr'], 3)}"
                         f" yaw {v['yaw_corr'] if v['yaw_corr'] is None else round(v['yaw_corr'], 3)}"
                         for n, v in scores.items())
        print(f"[bench registration] {kind} step {step}: loss {loss:.4g} {shown}", file=sys.stderr, flush=True)

    def save(step: int) -> None:
        _save_state(state_path, module, opt, rng, step, train_s, time.perf_counter() - wall0, points, meta)
        if on_save is not None:
            on_save(points)

    if start == 1:
        record(0, float("nan"))
    for step in range(start, steps + 1):
        t0 = time.perf_counter()
        prev, cur, T = batch_of([sample_pair(kind, train, rng, reverse) for _ in range(B)], cfg)
        loss = module._frame_losses(estimate_pairs(module, prev, cur), T).total
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        train_s += time.perf_counter() - t0
        if step % every == 0 or step == steps:
            record(step, loss.item())
        if saving and (step % checkpoint_every == 0 or step == steps):
            save(step)
    return points


def validation_batches(kind: str, sequences: list[Sequence], cfg: Any, pairs: int = VALIDATION_PAIRS,
                       seed: int = 123) -> list:
    """Fixed batches of ``pairs`` validation pairs of ``kind`` (the same for every curve)."""
    rng = np.random.default_rng(seed)
    B = int(cfg.data.batch_size)
    drawn = [sample_pair(kind, sequences, rng) for _ in range(pairs)]
    return [batch_of(drawn[i:i + B], cfg) for i in range(0, pairs, B)]


def plot(curves: dict[str, list[dict]], path: Path, styles: dict[str, tuple[str, str]] | None = None) -> Path:
    """Forward and yaw correlation (top) and nRMSE (bottom, log scale) vs optimizer steps, one line
    per (training kind, scored kind); missing values (a constant prediction) are gaps. ``styles``:
    curve name -> (colour, line style). One legend under the panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8), sharex=True)
    panels = (("forward_corr", "forward motion", "correlation with the truth"),
              ("yaw_corr", "yaw", "correlation with the truth"),
              ("forward_nrmse", "forward motion", "nRMSE (1 = predicting the mean)"),
              ("yaw_nrmse", "yaw", "nRMSE (1 = predicting the mean)"))
    for ax, (key, title, ylabel) in zip(axes.flat, panels):
        for kind, pts in curves.items():
            scored_kinds = [k for k in pts[0] if isinstance(pts[0][k], dict)]
            for scored in scored_kinds:
                values = [np.nan if p[scored].get(key) is None else p[scored][key] for p in pts]
                colour, line = (styles or {}).get(kind, (None, "-"))
                label = f"trained on {kind}, scored on {scored} pairs" if len(scored_kinds) > 1 or scored != kind \
                    else kind
                ax.plot([p["step"] for p in pts], values, marker="o", ms=3, color=colour, ls=line, label=label)
        if key.endswith("corr"):
            ax.axhline(0.0, color="grey", lw=0.8)
            ax.set_ylim(-1, 1)
        else:
            ax.axhline(1.0, color="grey", lw=0.8)
            ax.set_yscale("log")
        ax.set(ylabel=ylabel, title=title)
    for ax in axes[1]:
        ax.set_xlabel("optimizer steps")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2 if len(labels) > 3 else 1, fontsize=8)
    fig.tight_layout(rect=(0, 0.04 + 0.025 * ((len(labels) + 1) // 2), 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


METRICS = ("forward_corr", "forward_nrmse", "yaw_corr", "yaw_nrmse")


def compare(files: list[str], out: Path) -> dict:
    """One plot of saved runs: each curve named by its run's overrides (or its folder), seed and
    kind; runs that differ only in the seed share a colour. Also writes ``<out>/compare.json``:
    per group (the name without the seed) and step, the mean, min and max of each score over the
    seeds that reached that step, and their train time and pairs/s."""
    curves, groups = {}, {}
    runs = [json.loads(Path(f).read_text()) for f in files]
    common = set.intersection(*(set(r.get("overrides") or []) for r in runs)) if len(runs) > 1 else set()
    for f, saved in zip(files, runs):  # each run named by the overrides the others do not share
        name = " ".join(o for o in saved.get("overrides") or [] if o not in common) or Path(f).parent.name
        for kind, pts in saved["curves"].items():
            group = f"{name} ({kind})"
            label = f"{name} seed {saved['seed']} ({kind})" if "seed" in saved else group
            curves[label] = pts
            groups.setdefault(group, []).append((saved.get("seed"), pts))
    colours = {g: f"C{i}" for i, g in enumerate(groups)}
    styles = {}
    for g, runs in groups.items():
        for j, (seed, _) in enumerate(runs):
            label = next(k for k, v in curves.items() if v is runs[j][1])
            styles[label] = (colours[g], ("-", "--", ":", "-.")[j % 4])
    summary = {g: summarise(runs) for g, runs in groups.items()}
    out.mkdir(parents=True, exist_ok=True)
    strict = json.loads(json.dumps({"benchmark": NAME, "files": list(files), "groups": summary}),
                        parse_constant=lambda c: None)
    (out / "compare.json").write_text(json.dumps(strict, indent=2))
    return {"benchmark": NAME, "compare": list(curves), "png": str(plot(curves, out / "compare.png", styles)),
            "json": str(out / "compare.json")}


def summarise(runs: list[tuple[Any, list[dict]]]) -> list[dict]:
    """Per step reached by any run: the seeds there and the mean / min / max of each score of
    every scored pair kind (the refined pose; ``levels`` per level), train seconds and pairs/s."""
    steps = sorted({p["step"] for _, pts in runs for p in pts})
    rows = []
    for step in steps:
        at = [(seed, next(p for p in pts if p["step"] == step)) for seed, pts in runs
              if any(p["step"] == step for p in pts)]
        row: dict[str, Any] = {"step": step, "seeds": [seed for seed, _ in at]}
        scored = [k for k, v in at[0][1].items() if isinstance(v, dict)]

        def spread(values: list) -> dict:
            v = [x for x in values if x is not None and np.isfinite(x)]
            return {"mean": float(np.mean(v)), "min": float(np.min(v)), "max": float(np.max(v))} if v else None

        for kind in scored:
            row[kind] = {m: spread([p[kind].get(m) for _, p in at]) for m in METRICS}
            levels = at[0][1][kind].get("levels") or {}
            row[kind]["levels"] = {lvl: {m: spread([(p[kind].get("levels") or {}).get(lvl, {}).get(m) for _, p in at])
                                         for m in METRICS} for lvl in levels}
        row["train_s"] = spread([p.get("train_s") for _, p in at])
        row["pairs_per_s"] = spread([p.get("pairs_per_s") for _, p in at])
        rows.append(row)
    return rows


def probe_module(module: Any, seq: Sequence, cfg: Any, pairs: int = PROBE_PAIRS) -> dict:
    """The pair probes of :mod:`dvlo4d.evaluation.probe` on ``pairs`` evenly spaced pairs of
    ``seq`` (empty banks, eval mode), for the refined pose and every level: mean forward motion
    [m] of normal and reversed pairs (a network that registers flips its sign), mean |t| [m] and
    |yaw| [deg] of a frame paired with itself (truth 0), and the truth of the normal pairs."""
    import torch

    from dvlo4d.evaluation.probe import yaw_deg
    from dvlo4d.geometry import quat_to_matrix

    idx = np.linspace(0, len(seq.rel) - 1, pairs).astype(int)
    was_training = module.training
    module.eval()

    def poses(prev: list[Frame], cur: list[Frame]) -> dict:
        a, b, _ = batch_of([(p, c, np.eye(4)) for p, c in zip(prev, cur)], cfg)
        with torch.no_grad():
            out = estimate_pairs(module, a, b)
        qs, ts = [*out.q, out.q_re], [*out.t, out.t_re]
        names = [f"l{len(out.q) - 1 - l}" for l in range(len(out.q))] + ["refined"]
        return {n: (t.numpy(), yaw_deg(quat_to_matrix(q).numpy())) for n, q, t in zip(names, qs, ts)}

    try:
        frames = [(seq.frames[i], seq.frames[i + 1]) for i in idx]
        normal = poses([f for f, _ in frames], [g for _, g in frames])
        reverse = poses([g for _, g in frames], [f for f, _ in frames])
        same = poses([f for f, _ in frames], [f for f, _ in frames])
    finally:
        module.train(was_training)
    truth = seq.rel[idx]
    result = {"pairs": int(pairs), "true_forward": float(truth[:, 0, 3].mean()),
              "true_abs_yaw": float(np.abs(np.degrees(np.arctan2(truth[:, 1, 0], truth[:, 0, 0]))).mean())}
    for name in normal:
        result[name] = {"forward": float(normal[name][0][:, 0].mean()),
                        "reversed_forward": float(reverse[name][0][:, 0].mean()),
                        "identical_translation": float(np.linalg.norm(same[name][0], axis=1).mean()),
                        "identical_abs_yaw": float(np.abs(same[name][1]).mean()),
                        "abs_yaw": float(np.abs(normal[name][1]).mean())}
    return result


def probe_states(args: argparse.Namespace) -> dict:
    """``--probe``: every ``<out>/state_*.pt`` probed on the validation sequence of its world."""
    import torch

    from dvlo4d.training.lit import DVLO4DModule

    out = Path(args.out)
    states = sorted(out.glob("state_*.pt"))
    if not states:
        raise SystemExit(f"bench registration --probe: no state_*.pt in {out}")
    cfg, _, val, _ = _world(args)
    _set_threads(args.threads or cfg.trainer.cpu_threads)
    names = list(parse_validation(args.validation_sequences)) if args.preset == "kitti" else ["32"]
    result = {"benchmark": NAME, "probe": True, "validation_sequences": names, "states": {}}
    for path in states:
        state = torch.load(path, map_location="cpu", weights_only=True)
        saved = json.loads(state["meta"])
        if saved.get("overrides") != list(args.overrides):
            raise SystemExit(f"bench registration --probe: {path} was trained with overrides {saved.get('overrides')}, "
                             f"not {list(args.overrides)}: give the same ones")
        torch.manual_seed(0)
        module = DVLO4DModule(cfg)
        module.load_state_dict(state["net"])
        result["states"][path.stem.removeprefix("state_")] = {
            "step": int(state["step"]), "meta": saved,
            **{name: probe_module(module, seq, cfg, args.probe_pairs) for name, seq in zip(names, val)}}
    (out / "probe.json").write_text(json.dumps(result, indent=2))
    return result


def parse_validation(entries: list[str]) -> dict[str, int]:
    """``["32:100", ...]`` -> ``{"32": 100, ...}``."""
    out = {}
    for entry in entries:
        seq, _, frames = str(entry).partition(":")
        if not seq or not frames.isdigit() or int(frames) < 2:
            raise SystemExit(f"bench registration --validation-sequences: expected ID:FRAMES (frames >= 2), got {entry!r}")
        out[seq] = int(frames)
    return out


def kitti_world(root: Path, frames: int, progress: bool = False, train: list[str] | None = None,
                validation: dict[str, int] | None = None) -> Path:
    """The KITTI-size world of ``--preset kitti`` under ``root`` (``root/kitti``): training sequences
    ``train`` (default 00-03) of ``frames`` frames (seed 0) and validation sequence 32 (seed 2000),
    generated when missing. Returns the KITTI root."""
    from dvlo4d.data.synth import generate_dataset
    from dvlo4d.demo import _have_sequence

    kitti_root = root / "kitti"
    jobs = [(train or KITTI_TRAIN, frames, 0)]
    jobs += [([seq], n, KITTI_VALIDATION_SEED) for seq, n in (validation or parse_validation(KITTI_VALIDATION)).items()]
    for seqs, n, seed in jobs:
        todo = [s for s in seqs if not _have_sequence(kitti_root, s, n)]
        if todo:
            print(f"[bench registration] generating kitti-preset sequences {', '.join(todo)} ({n} frames, seed {seed})",
                  file=sys.stderr, flush=True)
            generate_dataset(kitti_root, preset="kitti", sequences=tuple(todo), frames=n, seed=seed, progress=progress)
    return kitti_root


def _world(args: argparse.Namespace) -> tuple[Any, list[Sequence], list[Sequence], Any]:
    """(cfg, training sequences, validation sequences, config path) of the chosen preset."""
    from dvlo4d.benchmarks.learning import VALIDATION_SEQUENCES, heldout_set
    from dvlo4d.demo import DEMO_CONFIG, DemoPlan, demo_config, make_world

    config = args.config or DEMO_CONFIG
    if args.preset == "tiny":
        plan = DemoPlan(Path(args.world), seed=0)
        cfg = demo_config(plan, False, list(args.overrides), config=config)
        make_world(plan, progress=False)
        heldout_set(plan, "validation", progress=False)  # generates the validation world on first use
        train = [load_sequence(plan.kitti_root, s, cfg) for s in plan.train_sequences]
        return cfg, train, [load_sequence(plan.kitti_root, VALIDATION_SEQUENCES[0], cfg)], config
    from dvlo4d.config import load_config

    cfg = load_config(config, list(args.overrides))
    root = kitti_world(Path(args.world), args.frames, train=list(args.train_sequences),
                       validation=parse_validation(args.validation_sequences))
    train = [load_sequence(root, s, cfg, lazy=True) for s in args.train_sequences]
    return cfg, train, [load_sequence(root, s, cfg, lazy=True) for s in parse_validation(args.validation_sequences)], config


def run(args: argparse.Namespace) -> dict:
    if args.compare:
        return compare(args.compare, Path(args.out))
    preset = getattr(args, "preset", "tiny")
    defaults = {"preset": preset, "frames": 200, "train_sequences": KITTI_TRAIN,
                "validation_sequences": KITTI_VALIDATION, "validation_pairs": VALIDATION_PAIRS, "checkpoint_every": 0,
                "resume": False}
    for key, value in defaults.items():
        if not hasattr(args, key):
            setattr(args, key, value)
    if getattr(args, "probe", False):
        args.probe_pairs = getattr(args, "probe_pairs", PROBE_PAIRS)
        return probe_states(args)
    if args.steps < 1 or args.every < 1 or args.validation_pairs < 1 or args.checkpoint_every < 0:
        raise SystemExit("bench registration: --steps, --every and --validation-pairs must be >= 1, "
                         "--checkpoint-every >= 0")
    import torch

    out = Path(args.out)
    cfg, train, val, config = _world(args)
    _set_threads(args.threads or cfg.trainer.cpu_threads)
    t0 = time.perf_counter()
    real = {"real": validation_batches("real", val, cfg, args.validation_pairs)}  # built once, shared by every curve
    moved = ({"moved": validation_batches("moved", val, cfg, args.validation_pairs), **real} if "moved" in args.kind
             else real)
    validation_sequence = (list(parse_validation(args.validation_sequences)) if args.preset == "kitti" else "32")
    result = {"benchmark": NAME, "config": str(config), "overrides": list(args.overrides), "seed": args.seed,
              "preset": args.preset, "world": str(args.world),
              "train_sequences": list(args.train_sequences) if args.preset == "kitti" else None,
              "batch_size": int(cfg.data.batch_size), "validation_sequence": validation_sequence,
              "validation_pairs": args.validation_pairs, "steps": args.steps, "torch_threads": torch.get_num_threads(),
              "wall_s": None, "curves": {}}
    out.mkdir(parents=True, exist_ok=True)

    def write(partial: bool) -> dict:
        result["wall_s"] = round(time.perf_counter() - t0, 1)
        result["complete"] = not partial
        strict = json.loads(json.dumps(result), parse_constant=lambda c: None)  # NaN -> null
        tmp = out / "registration.json.tmp"
        tmp.write_text(json.dumps(strict, indent=2))
        tmp.replace(out / "registration.json")
        return strict

    meta = {"config": str(config), "overrides": list(args.overrides), "preset": args.preset,
            "train_sequences": list(args.train_sequences) if args.preset == "kitti" else None,
            "world": str(Path(args.world).resolve()), "validation_pairs": args.validation_pairs,
            "validation_sequences": validation_sequence}
    for kind in args.kind:
        def on_save(points: list[dict], kind: str = kind) -> None:
            result["curves"][kind] = points
            write(partial=True)

        result["curves"][kind] = registration_curve(
            cfg, kind, train, moved if kind == "moved" else real, args.steps, args.every, args.seed,
            state_path=out / f"state_{kind}.pt", checkpoint_every=args.checkpoint_every, resume=args.resume,
            meta=meta, on_save=on_save)
    strict = write(partial=False)
    return strict | {"png": str(plot(result["curves"], out / "registration.png"))}
