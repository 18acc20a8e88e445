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
from pathlib import Path

from dvlo4d.benchmarks.registration.compare import compare, summarise
from dvlo4d.benchmarks.registration.curve import load_state, registration_curve, save_state
from dvlo4d.benchmarks.registration.curve_data import (
    KITTI_TRAIN,
    KITTI_VALIDATION,
    KITTI_VALIDATION_SEED,
    PRESETS,
    kitti_world,
    load_world,
    parse_validation,
)
from dvlo4d.benchmarks.registration.frames import FRAME_CACHE, Frame, LazyFrames, Sequence, load_sequence
from dvlo4d.benchmarks.registration.pairs import (
    KINDS,
    MAX_X,
    MAX_Y,
    MAX_YAW_DEG,
    VALIDATION_PAIRS,
    batch_of,
    moved_frame,
    random_motion,
    sample_pair,
    validation_batches,
)
from dvlo4d.benchmarks.registration.plot import plot
from dvlo4d.benchmarks.registration.probe import PROBE_PAIRS, probe_module, probe_states
from dvlo4d.benchmarks.registration.results import NAME
from dvlo4d.benchmarks.registration.scores import METRICS, estimate_pairs, pair_scores, score
from dvlo4d.benchmarks.registration.train import train_curves

__all__ = [  # the benchmark's entry (dvlo4d.cli.bench) and its parts, importable from here
    "EXAMPLES",
    "FRAME_CACHE",
    "HELP",
    "KINDS",
    "KITTI_TRAIN",
    "KITTI_VALIDATION",
    "KITTI_VALIDATION_SEED",
    "MAX_X",
    "MAX_Y",
    "MAX_YAW_DEG",
    "METRICS",
    "NAME",
    "PRESETS",
    "PROBE_PAIRS",
    "VALIDATION_PAIRS",
    "Frame",
    "LazyFrames",
    "Sequence",
    "add_arguments",
    "batch_of",
    "compare",
    "estimate_pairs",
    "kitti_world",
    "load_sequence",
    "load_state",
    "load_world",
    "moved_frame",
    "pair_scores",
    "parse_validation",
    "plot",
    "probe_module",
    "probe_states",
    "random_motion",
    "registration_curve",
    "run",
    "sample_pair",
    "save_state",
    "score",
    "summarise",
    "train_curves",
    "validation_batches",
]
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


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, default=300, help="optimizer steps per pair kind")
    p.add_argument("--every", type=int, default=50, help="score every this many steps")
    p.add_argument(
        "--kind", nargs="+", choices=KINDS, default=["moved", "real"], help="pair kinds to train on, one curve each"
    )
    p.add_argument("--config", default=None, help="experiment YAML (default: conf/experiment/demo.yaml)")
    p.add_argument("--out", default="bench_registration", help="output folder")
    p.add_argument("--world", default="demo_world", help="folder of the synthetic worlds (as bench learning)")
    p.add_argument("--seed", type=int, default=0, help="seed of the network and of the training pairs")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: trainer.cpu_threads)")
    p.add_argument(
        "--preset",
        choices=PRESETS,
        default="tiny",
        help="world: the demo's tiny one or a KITTI-size one (64 beams, 1241 x 376 images)",
    )
    p.add_argument("--frames", type=int, default=200, help="frames per training sequence of the kitti preset")
    p.add_argument(
        "--train-sequences",
        nargs="+",
        default=KITTI_TRAIN,
        metavar="ID",
        help="training sequences of the kitti preset (seed 0)",
    )
    p.add_argument(
        "--validation-sequences",
        nargs="+",
        default=KITTI_VALIDATION,
        metavar="ID:FRAMES",
        help="validation sequences of the kitti preset (seed 2000) and their frames",
    )
    p.add_argument(
        "--validation-pairs", type=int, default=VALIDATION_PAIRS, help="fixed validation pairs scored at every point"
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=0,
        help="save <out>/state_<kind>.pt and the partial JSON every this many steps (0: never)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue each curve from <out>/state_<kind>.pt when it is there (default: start afresh)",
    )
    p.add_argument(
        "--probe",
        action="store_true",
        help="no training: probe the saved states of --out (identical, normal and reversed validation "
        "pairs, per level) into <out>/probe.json",
    )
    p.add_argument("--probe-pairs", type=int, default=PROBE_PAIRS, help="validation pairs per --probe")
    p.add_argument(
        "--compare",
        nargs="+",
        default=None,
        metavar="JSON",
        help="plot saved registration.json files together into <out>/compare.png; no training (default: train)",
    )
    p.add_argument("overrides", nargs="*", help="dotted key=value config overrides, e.g. optim.lr=1e-3")


def run(args: argparse.Namespace) -> dict:
    """``--compare``, ``--probe`` or the training run (:func:`train_curves`); a namespace built by
    hand may leave out the options of the kitti preset, checkpoints and the probe (their defaults)."""
    if args.compare:
        return compare(args.compare, Path(args.out))
    preset = getattr(args, "preset", "tiny")
    defaults = {
        "preset": preset,
        "frames": 200,
        "train_sequences": KITTI_TRAIN,
        "validation_sequences": KITTI_VALIDATION,
        "validation_pairs": VALIDATION_PAIRS,
        "checkpoint_every": 0,
        "resume": False,
    }
    for key, value in defaults.items():
        if not hasattr(args, key):
            setattr(args, key, value)
    if getattr(args, "probe", False):
        args.probe_pairs = getattr(args, "probe_pairs", PROBE_PAIRS)
        return probe_states(args)
    if args.steps < 1 or args.every < 1 or args.validation_pairs < 1 or args.checkpoint_every < 0:
        raise SystemExit(
            "bench registration: --steps, --every and --validation-pairs must be >= 1, --checkpoint-every >= 0"
        )
    return train_curves(args)
