"""Schema of the ``data`` config section (shards, clips, transforms, loaders)."""

from __future__ import annotations

from dataclasses import dataclass, field


# one line per field, not formatted: its trailing comment is its docs/CONFIG.md entry (dvlo4d.config.reference)
# fmt: off
@dataclass
class DataConfig:
    # where the shards are (written by `dvlo4d shards`)
    train_shards: str = "shards/kitti_train"  # training clip shard set (dvlo4d shards --kind clips)
    val_shards: str = "shards/kitti_val"  # validation sequence shard set (dvlo4d shards --kind sequences)
    train_sequences: list[str] = field(default_factory=lambda: [f"{i:02d}" for i in range(7)])  # KITTI 00-06 (Section IV-A)
    val_sequences: list[str] = field(default_factory=lambda: ["07", "08", "09", "10"])  # KITTI 07-10 (Section IV-A)
    # test split (a `sequences` shard set like val; by default the paper's evaluation sequences)
    test_shards: str = "shards/kitti_val"  # test sequence shard set
    test_sequences: list[str] = field(default_factory=lambda: ["07", "08", "09", "10"])  # test sequences
    clip_len: int = 60  # T_C: frame pairs per training clip (Section IV-B)
    sub_clip_len: int = 3  # T_s: frames per sub-clip of the Collective Average Loss
    batch_size: int = 8  # clips per batch of one rank (Lightning's convention); with global_batch_size: the micro-batch of gradient accumulation
    global_batch_size: int | None = None  # clips per optimizer step over all ranks (null: batch_size x devices x nodes); per rank = global / world, accumulated in micro-batches of batch_size (data/batch_plan.py)
    num_workers: int = 4  # data-loader worker processes per rank
    # batches each loader worker prepares ahead; a full-size batch is several GB, so keep it small
    prefetch_factor: int = 1  # batches each worker prepares ahead (a full-size batch is several GB)
    # remote shard sets (data.*_shards = http(s):// URL or pattern, or pipe: command; docs/DATA.md "Remote shards")
    shuffle_buffer: int = 4  # clips per loader worker in the streaming shuffle buffer (remote training shards; <= 1: none)
    remote_retries: int = 3  # reconnections per shard after a dropped or stalled connection; then the rest of the shard is skipped
    remote_timeout_s: float = 30.0  # seconds a remote connect or read may stall before it counts as dropped
    remote_min_bytes_per_s: float = 65536.0  # a remote transfer slower than this over any remote_timeout_s window counts as stalled (dropped and retried); 0: no floor
    remote_retry_window_s: float = 300.0  # seconds an unreachable shard server is retried (capped exponential backoff) before the run saves last.ckpt and exits 75 (requeue; docs/FAULT_TOLERANCE.md)
    allow_pipe: bool = False  # data.*_shards may be a pipe: command (run by the shell); off, so that a config from elsewhere cannot run commands unasked
    # cylindrical grid (EfficientLO-Net, IRMVLab/EfficientLO-Net; docs/ARCHITECTURE.md)
    grid_h: int = 64  # rows of the cylindrical grid (EfficientLO-Net: 64)
    grid_w: int = 1800  # columns of the cylindrical grid (EfficientLO-Net: 1800 = 0.2 deg)
    fov_up_deg: float = 2.0  # upper vertical FOV limit [deg] (HDL-64E)
    fov_down_deg: float = -24.8  # lower vertical FOV limit [deg] (HDL-64E)
    crop_radius: float = 30.0  # horizontal range crop [m] (EfficientLO-Net PyTorch)
    # images zero-padded to this size (after data.image_scale), DVLO: 384 x 1296
    image_h: int = 384  # padded image height (DVLO: 384)
    image_w: int = 1296  # padded image width (DVLO: 1296)
    image_scale: float = 1.0  # images (and their projections) are resized by this factor before padding; 1 = KITTI as is
    # robustness settings of Table V
    frame_step: int = 1  # 2 = the paper's 5 Hz setting (pairs t-2 -> t)
    lidar_noise_sigma: float = 0.0  # Gaussian noise [m] added to every LiDAR coordinate
    augment: bool = True  # EfficientLO-Net augmentation, drawn per frame (training only; transforms.py)
    aug_prob: float = 0.5  # probability that a frame (aug_per=frame) or a clip (aug_per=clip) is augmented
    # frame: an own A_t per frame, targets A_{t-1} T inv(A_t) (EfficientLO-Net's per-pair draw, generalised);
    # clip: one A per clip, targets A T inv(A): the motion history stays as smooth as at test time
    aug_per: str = "frame"  # "frame" (per-frame draws, the references) or "clip" (one draw per clip, ours)
    reverse_prob: float = 0.0  # probability that a training clip is played backwards, poses inverted (ours; 0 = the paper)
    # decoded, projected training clips kept in memory up to this many MB (0: off); needs augment=false,
    # lidar_noise_sigma=0 and num_workers=0 (the cache lives in the training process; data/clip_cache.py)
    cache_mb: float = 0.0  # MB of decoded, projected training clips kept in memory (0: off; needs augment=false, num_workers=0)
    # corrupt shard members are skipped and counted; at most one warning per this many seconds
    corrupt_warn_interval_s: float = 30.0  # at most one corrupt-sample warning per this many seconds
    max_corrupt_fraction: float = 0.01  # stop with an error naming the shards once more than this fraction of the training clips (distinct, per rank) is corrupt
# fmt: on
