"""Evaluation: run a trained model over whole sequences, in frame order, with the memory banks
carried over the whole sequence (a sliding window of T_h frames), and score it like the paper.

Sources are a KITTI odometry root or a ``sequences`` shard set (``dvlo4d shards --kind
sequences``). The robustness settings of Table V: ``10hz`` (as recorded), ``5hz`` (pairs
t-2 -> t, every second scan dropped) and ``noise`` (Gaussian noise of ``noise_sigma`` metres on
every LiDAR coordinate).

Threads: ``threads`` (``dvlo4d evaluate --threads``) N > 0 uses N torch threads, 0 the rule of
:mod:`dvlo4d.runtime.threads` (batch 1: one thread for a tiny model); the default None applies the rule
unless the caller already lowered torch's thread count. Progress: a bar per sequence on a
terminal; elsewhere (a log file) one line every ~10 s with pairs done, pairs/s and the time left
(:class:`dvlo4d.runtime.progress.Ticker`), for the network and for KISS-ICP alike.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dvlo4d.checkpoint import load_trained
from dvlo4d.data import kitti
from dvlo4d.data.clip_batch import ClipBatch
from dvlo4d.data.sequence_walk import chunk_spans, sequence_pairs
from dvlo4d.data.shards import RawClip, ShardSet, read_kitti_clip
from dvlo4d.data.transforms import ClipTransform, collate
from dvlo4d.errors import ConfigError
from dvlo4d.evaluation.baselines import KISS_ICP, iter_scans, kiss_icp_available, kiss_icp_poses, parse_baselines
from dvlo4d.evaluation.trajectories import MEAN_VELOCITY, ZERO_MOTION
from dvlo4d.model.predict import WithNetwork, chunk_memory, predict_chunk

log = logging.getLogger(__name__)
ROW_NAMES = {ZERO_MOTION: "zero-motion", MEAN_VELOCITY: "mean-velocity"}

SETTINGS = ("10hz", "5hz", "noise")
DEFAULT_NOISE_SIGMA = 0.02  # [m]; the paper does not give its sigma


@dataclasses.dataclass
class SequenceSource:
    """Frames of one sequence from a KITTI root or a sequences shard set."""

    sequence: str
    num_frames: int
    Tr: np.ndarray  # (4, 4) velodyne -> cam0
    gt_cam: np.ndarray | None  # (N, 4, 4) KITTI camera-0 poses, None when unlabeled
    read: Callable[[int, int], RawClip]  # (first, last) -> frames first..last inclusive


def kitti_source(root: str | Path, seq: str) -> SequenceSource:
    s = kitti.open_sequence(root, seq)
    return SequenceSource(seq, len(s), s.calib.Tr, s.poses, lambda a, b: read_kitti_clip(s, a, b - a + 1))


def shard_source(shards: ShardSet, seq: str) -> SequenceSource:
    """A sequence of a ``sequences`` shard set; its ground truth is rebuilt while streaming from
    the stored float64 LiDAR-frame relative poses (see :func:`predict_sequence`)."""
    first = shards.read_frames(seq, 0, 0)
    return SequenceSource(
        seq, int(shards.sequences[seq]["num_frames"]), first.Tr, None, lambda a, b: shards.read_frames(seq, a, b)
    )


def sequence_chunks(
    source: SequenceSource, transform: ClipTransform, chunk_len: int
) -> Iterator[tuple[ClipBatch, RawClip]]:
    """(batch (B = 1), raw frames) of ``chunk_len`` pairs of one sequence in frame order (pairs
    of frames ``frame_step`` apart); consecutive chunks share their boundary frame."""
    for span in chunk_spans(source.num_frames, transform.frame_step, chunk_len):
        raw = source.read(span.first_frame, span.last_frame)
        batch = collate([transform(raw, 0, False, source.sequence)], 1)
        batch.chunk = span.position()
        yield batch, raw


def truncated(source: SequenceSource, frames: int | None) -> SequenceSource:
    """``source`` limited to its first ``frames`` frames (None: all)."""
    if frames is None or frames >= source.num_frames:
        return source
    gt = source.gt_cam[:frames] if source.gt_cam is not None else None
    return dataclasses.replace(source, num_frames=max(int(frames), 2), gt_cam=gt)


def phase_ticker(what: str, total: int, unit: str = "pairs", progress: bool = True):
    """A :class:`~dvlo4d.runtime.progress.Ticker` of a phase when ``progress`` and no terminal
    shows a bar (stderr is not a terminal), else None."""
    from dvlo4d.runtime.progress import Ticker, is_terminal

    return (
        Ticker(what, total, unit, say=lambda line: print(line, flush=True)) if progress and not is_terminal() else None
    )


@torch.no_grad()
def predict_sequence(
    module: WithNetwork,
    source: SequenceSource,
    transform: ClipTransform,
    chunk_len: int = 60,
    progress: bool = True,
    tick: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Predicted LiDAR-frame relative poses (P, 4, 4) of every pair of the sequence, and the
    recorded float64 ground truth between consecutive source frames (10 Hz; None if unlabeled).
    ``progress``: a bar on a terminal, else a line every ~10 s (module docstring). ``tick(done,
    total)`` is called after every chunk with the pairs done (it may raise to stop the pass)."""
    net = module.net.eval()
    device = next(net.parameters()).device
    pairs = sequence_pairs(source.num_frames, transform.frame_step)
    memory = None
    out, gt = [], []
    lines = phase_ticker(f"[evaluate] sequence {source.sequence}", pairs, progress=progress)
    with tqdm(
        total=pairs, desc=f"sequence {source.sequence}", unit="pair", disable=not progress or lines is not None
    ) as bar:
        for batch, raw in sequence_chunks(source, transform, chunk_len):
            memory = chunk_memory(net, memory, batch.clip_start, 1, device)
            pred, memory = predict_chunk(net, batch.to(device), memory)
            out.append(pred[0].double().cpu().numpy())
            gt.append(raw.rel_poses)
            bar.update(pred.shape[1])
            if lines is not None:
                lines.update(pred.shape[1])
            if tick is not None:
                tick(sum(len(o) for o in out), pairs)
    if lines is not None:
        lines.finish()
    empty = np.zeros((0, 4, 4))
    labeled = bool(gt) and all(g is not None for g in gt)
    return (np.concatenate(out) if out else empty), (np.concatenate(gt) if labeled else None)


def eval_transform(module: WithNetwork, setting: str, noise_sigma: float | None) -> ClipTransform:
    """The model's own data settings (grid, crop, image size) with the robustness setting."""
    if setting not in SETTINGS:
        raise ConfigError(f"--setting must be one of {SETTINGS}, got {setting!r}")
    base = ClipTransform.from_config(module.cfg.data, module.cfg.run.seed)
    return dataclasses.replace(
        base,
        frame_step=2 if setting == "5hz" else 1,
        lidar_noise_sigma=(noise_sigma if noise_sigma is not None else DEFAULT_NOISE_SIGMA)
        if setting == "noise"
        else 0.0,
    )


def detect_protocol(shards: str | Path | None) -> str:
    """ "argoverse" for shards written from Argoverse logs (Table II: ATE / RPE), else "kitti"."""
    if shards is None:
        return "kitti"
    return "argoverse" if ShardSet(shards).manifest["created"].get("dataset") == "argoverse" else "kitti"


def kiss_icp_row_possible() -> bool:
    """Whether the KISS-ICP row can be made; if not, says so in one warning line."""
    if kiss_icp_available():
        return True
    log.warning("KISS-ICP row skipped: the kiss-icp package is not installed (pip install 'dvlo4d[baselines]')")
    return False


def kiss_icp_trajectory(
    source: SequenceSource, frame_step: int, start: np.ndarray, progress: bool = False
) -> np.ndarray:
    """KISS-ICP on every ``frame_step``-th scan of ``source``, as a camera-0 trajectory
    (M, 4, 4) starting at ``start`` (the scored frame, like the network's estimate);
    ``progress``: a line every ~10 s where no terminal shows a bar."""
    from dvlo4d.evaluation.trajectories import lidar_relative_to_cam_trajectory
    from dvlo4d.geometry import relative_poses

    lines = phase_ticker(
        f"[evaluate] KISS-ICP on sequence {source.sequence}",
        len(range(0, source.num_frames, frame_step)),
        "scans",
        progress,
    )

    def scans() -> Iterator[np.ndarray]:
        for scan in iter_scans(source.read, source.num_frames, frame_step):
            yield scan
            if lines is not None:
                lines.update(1)

    lidar = kiss_icp_poses(scans())  # (M, 4, 4), P_0 = I
    if lines is not None:
        lines.finish()
    return lidar_relative_to_cam_trajectory(relative_poses(lidar), source.Tr, start=start)


def check_cameras(
    module: WithNetwork, ckpt: str | Path, shards: ShardSet | None, kitti_root: str | Path | None
) -> None:
    """The checkpoint's camera count N_c against the data's, before any forward pass (a KITTI
    tree has one camera, image_2)."""
    want = int(module.cfg.model.num_cameras)
    have = shards.num_cameras if shards is not None else 1
    if have != want:
        data = shards.root if shards is not None else kitti_root
        raise ConfigError(
            f"{ckpt} was trained with model.num_cameras={want}, but {data} holds {have} camera(s) per frame: "
            f"evaluate it on data with {want} camera(s), or train a checkpoint for {have}"
        )


def evaluate(
    ckpt: str | Path,
    sequences: list[str],
    out: str | Path,
    kitti_root: str | Path | None = None,
    shards: str | Path | None = None,
    setting: str = "10hz",
    noise_sigma: float | None = None,
    baselines: bool | str | Sequence[str] = False,
    baseline_translation: np.ndarray | None = None,
    device: str = "cpu",
    progress: bool = True,
    protocol: str | None = None,
    trust_checkpoint: bool = False,
    threads: int | None = None,
    frames: int | None = None,
    kiss_icp: bool = True,
) -> list:
    """Run and score a checkpoint; writes poses/, metrics.json/.csv, table.md and plots to ``out``.

    ``baselines`` (:func:`dvlo4d.evaluation.baselines.parse_baselines`: True, or names from
    ``zero-motion,mean-velocity,kiss-icp``) adds reference rows; KISS-ICP runs on the same scans
    (every ``frame_step``-th; without the LiDAR noise of ``--setting noise``) and is skipped
    with one warning when the package is absent. The mean velocity's step is
    ``baseline_translation`` (e.g. the training sequences' mean, camera-0 frame) or, if None,
    each sequence's own mean (an oracle: it knows the average speed). ``protocol`` (default:
    :func:`detect_protocol`) picks the table layout: KITTI t_rel/r_rel or Argoverse ATE/RPE.
    ``trust_checkpoint`` (``--trust-checkpoint``) loads a checkpoint that needs full unpickling.
    ``threads``: torch threads on a CPU (module docstring). ``frames``: score only the first
    ``frames`` frames of each sequence (None: whole sequences; the demo's budget shortens them).
    ``kiss_icp=False`` leaves the KISS-ICP row out even where ``baselines`` names it (the demo's
    budget, when it does not fit)."""
    from dvlo4d.evaluation.report import check_output_name, write_run_outputs
    from dvlo4d.evaluation.trajectories import lidar_relative_to_cam_trajectory, reference_baselines

    if (kitti_root is None) == (shards is None):
        raise ConfigError("give exactly one of --kitti-root or --shards")
    for seq in sequences:
        check_output_name(seq)
    wanted = parse_baselines(baselines)
    kiss = kiss_icp and "kiss-icp" in wanted and kiss_icp_row_possible()
    shard_set = ShardSet(shards) if shards is not None else None
    if shard_set is not None:
        shard_set.clips_of(list(sequences))  # an unknown sequence: a clear error before any work
        for seq in sequences:  # clip shards (training clips) instead of whole sequences: the same
            shard_set.sequence_clips(seq)
    else:
        for seq in sequences:
            kitti.open_sequence(kitti_root, seq)
    module = load_trained(ckpt, device, trust_checkpoint)
    check_cameras(module, ckpt, shard_set, kitti_root)
    if module.device.type == "cpu":
        from dvlo4d.runtime.threads import use_threads

        use_threads(
            module.cfg.data,
            1,
            threads,
            cameras=int(module.cfg.model.num_cameras),
            say=(lambda line: print(f"[evaluate] {line}", flush=True)) if progress else None,
        )
    transform = eval_transform(module, setting, noise_sigma)
    results, gts, kiss_ests = {}, {}, {}
    for seq in sequences:
        source = kitti_source(kitti_root, seq) if shard_set is None else shard_source(shard_set, seq)
        source = truncated(source, frames)
        rel, gt_rel = predict_sequence(module, source, transform, int(module.cfg.data.clip_len), progress)
        gt_cam = source.gt_cam
        if gt_cam is None and gt_rel is not None:
            gt_cam = lidar_relative_to_cam_trajectory(gt_rel, source.Tr)
        if gt_cam is None:
            raise ConfigError(f"sequence {seq} has no ground truth: it cannot be scored (use the online API)")
        gt = gt_cam[:: transform.frame_step][: len(rel) + 1]
        est = lidar_relative_to_cam_trajectory(rel, source.Tr, start=gt[0])
        results[seq], gts[seq] = (gt, est), gt
        if kiss:
            kiss_ests[seq] = kiss_icp_trajectory(source, transform.frame_step, gt[0], progress)[: len(gt)]
    refs = reference_baselines(gts, baseline_translation) if wanted else {}
    refs = {n: refs[n] for n in (ZERO_MOTION, MEAN_VELOCITY) if n in refs and ROW_NAMES[n] in wanted}
    if kiss:
        refs[KISS_ICP] = kiss_ests
    return write_run_outputs(Path(out), results, baselines=refs or None, protocol=protocol or detect_protocol(shards))
