"""Schema of the ``model`` config section. Defaults are the paper size (Section IV-B).

Per-level lists run from the finest level l0 to the coarsest l(L-1), as in EfficientLO-Net's
code; the network's pose outputs run the other way (coarsest first, INTERFACES.md). Where a value
is marked [paper] it is printed in the DVLO4D paper; [ELO] is EfficientLO-Net's PyTorch code
(IRMVLab/EfficientLO-Net), [DVLO] the DVLO code (IRMVLab/DVLO), [DETR] Deformable DETR
(fundamentalvision/Deformable-DETR) and [ours] is a choice the paper and the references leave open.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

FUSION_STRATEGIES = ("query", "attention", "cnn", "clustering", "none")  # model.fusion, Table VII (+ Table VI)
POSE_SOLVERS = ("regression", "procrustes", "point_to_plane")  # model.pose_solver

# Checkpoint compatibility: model keys added after checkpoints were written, with the behaviour
# those checkpoints were trained with (not the new default). A stored model config that lacks
# one of them gets this value, wherever it is read (DVLO4D, DVLO4DModule, evaluate, Odometry).
LEGACY_MODEL_VALUES: dict[str, Any] = {
    "tiu_update": "direct",  # before model.tiu_update, Eq. 6-7 were read "direct"
    "tiu_activation": "relu",  # before model.tiu_activation, the TIU MLPs used ReLU
}


def with_legacy_defaults(model: Mapping[str, Any]) -> dict[str, Any]:
    """A stored model config (plain mapping) with :data:`LEGACY_MODEL_VALUES` filled in where it
    lacks them; a complete config comes back unchanged."""
    return {**LEGACY_MODEL_VALUES, **model}


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_pair(p: Any) -> bool:
    return isinstance(p, (list, tuple)) and len(p) == 2 and all(_is_int(x) and x >= 1 for x in p)


def _every(ok: Any, v: Any) -> bool:
    """``v`` is a list whose every entry (of nested lists too) passes ``ok``."""
    return isinstance(v, (list, tuple)) and all(_every(ok, x) if isinstance(x, (list, tuple)) else ok(x) for x in v)


_POSITIVE_INTS = (
    "num_cameras",
    "history_len",
    "cost_init_k",
    "cost_k",
    "cost_patch_k",
    "up_k",
    "sqf_heads",
    "sqf_points",
    "tiu_heads",
    "cost_dim",
    "tiu_dim",
)
_PAIRS = (
    "cost_init_window",
    "cost_patch_window",
    "fine_cost_window",
    "up_window",
    "cluster_region",
    "solver_window",
    "solver_normal_window",
)
_PAIR_LISTS = ("strides", "sa_windows", "image_strides", "cost_windows")
_INT_LISTS = ("channels", "sa_hidden", "image_channels", "sa_k")
_RADIUS_LISTS = ("sa_radius", "cost_radius", "up_radius")


def range_problems(model: Mapping[str, Any]) -> list[str]:
    """Every ``model.*`` value out of its range, as ``model.key=value must be ...`` (all of them,
    so that ``dvlo4d config`` names every bad key at once)."""
    checks: list[tuple[str, Any, str]] = [(k, lambda v: v >= 1, "must be >= 1") for k in _POSITIVE_INTS]
    checks += [("head_dropout", lambda v: 0 <= v < 1, "must be in [0, 1)")]
    checks += [(k, _is_pair, "must be [rows, cols], two integers >= 1") for k in _PAIRS]
    checks += [
        (
            k,
            lambda v: isinstance(v, (list, tuple)) and all(_is_pair(p) for p in v),
            "must be a list of [rows, cols] pairs of integers >= 1",
        )
        for k in _PAIR_LISTS
    ]
    checks += [
        (k, lambda v: _every(lambda c: _is_int(c) and c >= 1, v), "must be a list of integers >= 1") for k in _INT_LISTS
    ]
    checks += [(k, lambda v: _every(lambda r: r > 0, v), "must be a list of radii > 0") for k in _RADIUS_LISTS]
    problems = []
    for key, ok, what in checks:
        if key not in model:
            continue
        value = model[key]
        try:
            good = bool(ok(value))
        except TypeError:  # a list where a number belongs, or the other way round
            good = False
        if not good:
            problems.append(f"model.{key}={value!r} {what}")
    return problems


@dataclass
class ModelConfig:
    """Every hyper-parameter of :class:`dvlo4d.model.network.DVLO4D`.

    Point encoder (Section III-A, [ELO]):
        strides: stride (rows, cols) of each level vs the previous one; 64 x 1800 ->
            16x225, 8x113, 4x57, 4x29 = 3600/904/228/116 queries [paper, ELO].
        channels: output channels of each level's set conv [ELO] (= the last MLP width).
        sa_hidden: hidden MLP widths of each set conv before ``channels`` [ELO].
        sa_windows: grouping window (rows, cols) on the finer grid per level [ELO].
        sa_k: neighbours per query (random-K inside window and radius) [ELO].
        sa_radius: neighbour radius in metres [ELO PyTorch; TF uses 0.5 at l0].
        wrap_azimuth: windows wrap around in azimuth. [ELO] wraps only its random-K grouping;
            we wrap every window on the cylinder (the seam is an artefact of the projection).
        fov_up_deg, fov_down_deg: vertical FOV of the input grid, used to re-project warped
            points [ELO]; ``load_config`` copies ``data.fov_*`` here and refuses a different
            explicit value (set ``data.fov_*`` only).

    Image encoder (Section III-A, [DVLO]):
        image_channels: channels of the four image levels [DVLO].
        image_strides: (first, second) conv stride of each block; (2, 3) then (1, 2) turns
            384 x 1296 into 64x216, 32x108, 16x54, 8x27 [DVLO].

    Sparse Query Fusion (Section III-B, Eq. 1-2):
        fusion: the local fuser at every level (Table VII): ``"query"`` (SQF, the paper's),
            ``"attention"`` (dense window attention, after Swin), ``"cnn"`` (EPNet LI-Fusion of the
            image feature at the projection), ``"clustering"`` (DVLO's context clusters), or
            ``"none"`` (LiDAR only, Table VI's "w/o SQF" row); dvlo4d/model/local_fusion.py.
        sqf_heads: attention heads of SQF and of ``"attention"`` [ours; DETR uses 8 on 256
            channels, l0 has only 16].
        sqf_points: M, sampling points per head and camera [DETR].
        num_cameras: N_c, cameras per frame (1 for KITTI image_2, 7 ring cameras on Argoverse);
            offsets and weights are per camera (Eq. 1's ``du^{ikj}``).
        fusion_window: side of the feature-pixel window of ``fusion: attention`` [Swin: 7].
        cluster_region: (rows, cols) feature pixels per clustering region of
            ``fusion: clustering`` [DVLO: 8 x 27 at every level].
        fusion_max_depth: points deeper than this (metres along the optical axis) are outside
            the fusion mask [DVLO PC_AREA_SCOPE z <= 70.4].

    Attentive cost volume and refinement (Section III-C, [ELO]):
        cost_dim: embedding width D of cost volumes, masks and up-convolutions [ELO].
        cost_hidden: first MLP width of those blocks [ELO].
        cost_init_window, cost_init_k: window and K_q of the initial (un-warped) cost volume,
            built at level L-2 and set-conv-pooled onto L-1 [ELO].
        cost_windows, cost_k: window and K_q of the refinement cost volumes, levels 0..L-2 [ELO].
        cost_patch_window, cost_patch_k: stage-2 (patch-to-patch) window and K [ELO].
        cost_radius: stage-2 radius per level 0..L-2 (the initial one uses level L-2's) [ELO].
        cost_query_radius: stage-1 radius (effectively unbounded) [ELO].
        fine_cost_target: what frame-1 level-0 points search in frame 2 at the finest refinement:
            ``"level"``, frame 2's level-0 points [ELO]; ``"input"``, every point of frame 2's
            input grid, each carrying the level-0 feature of the cell it falls in [ours]. A
            coarse level 0 (the tiny 8 x 64) samples the surfaces too sparsely to measure a
            turn; point-to-point ICP from level-0 points registers yaw against the input grid
            (correlation 0.84-0.97) and not against level 0 (0.25).
        fine_cost_window: the stage-1 window (rows, cols) on frame 2's input grid of
            ``fine_cost_target: input`` (``cost_windows[0]`` is on the level-0 grid) [ours].
        up_window, up_k, up_radius: up-convolution of embeddings and masks from level l+1 onto
            level l, radius per level 0..L-2 [ELO].
        head_hidden, head_dropout: pose head FC width and dropout [ELO].
        pose_solver: where the refinement levels' residual poses come from: ``"regression"``, the
            FC pose heads [paper, ELO]; ``"procrustes"``, a damped weighted point-to-point
            Gauss-Newton step on soft correspondences and learned confidences
            (dvlo4d/model/pose_solver.py; DMLO's learned matching + geometric pose) [ours];
            ``"point_to_plane"``, re-matched point-to-plane Gauss-Newton steps of the level's
            points onto frame 2's input grid, weighed by learned confidences and a Geman-McClure
            kernel (dvlo4d/model/point_to_plane.py; Chen & Medioni's residual, Low's
            linearisation, KISS-ICP's kernel) [ours]. The coarsest pose still comes from the TIU
            (or its head).
        solver_damping: lambda of that step's normal equations (m^2; confidences sum to 1) [ours].
        solver_prior: ``point_to_plane``: what the damping holds the directions no plane
            constrains at: ``"identity"``, the zero step (the coarser level's pose); ``"head"``, the
            residual of a pose head per level (the paper's FC head on the pooled embedding, whose
            features carry the image), a Gaussian prior of weight ``solver_damping``
            (dvlo4d/model/point_to_plane.py; the ``tunnel`` world's motion along the track) [ours].
        solver_iterations: Gauss-Newton steps per refinement level, each on matches found again
            around the points moved by the steps before (ICP-like; stage 1 of the cost volume
            only, the confidences kept) [ours]. With ``point_to_plane`` each step matches again.
        solver_gate: ``point_to_plane``: the farthest match (m), also the radius of the plane fit
            around a match; the kernel scale anneals from the gate to a third of it over a
            level's steps (KISS-ICP: gate 3 sigma, kernel sigma) [ours].
        solver_window: ``point_to_plane``: the window (rows, cols) of frame 2's input grid
            searched around a point's own pixel [ours].
        solver_normal_window: ``point_to_plane``: the window (rows, cols) of the input grid whose
            points (within the gate) fit a match's plane [ours].
        photometric_weight: ``point_to_plane``: beta, the weight of the camera's photometric
            Gauss-Newton terms added to every step (0: none, the paper's); the current frame's
            input points seen by a camera, coloured in its image, matched in the previous image
            (dvlo4d/model/photometric.py; DVL-SLAM's direct alignment). A LiDAR-only network
            (``fusion: none``) has no camera and no such terms [ours].
        photometric_kernel: the Geman-McClure scale of the colour residual (normalised image
            units) [ours].
        photometric_strides: the box filter of the images per refinement level 0..L-2 (finest
            first; empty: 2^l at level l, 1, 2, 4 for four levels): coarse images first, a wider
            basin [ours].
        photometric_threshold: the photometric terms enter only the directions whose plane
            information (an eigenvalue of the step's normal matrix, confidences summing to 1) is
            below this: the camera fills what the planes leave free and cannot bias the rest
            (degeneracy-aware fusion, Zhang et al., ICRA 2016) [ours].
        pose_init: ``"identity"``: every pose output layer (refinement heads, TIU heads) starts
            at the identity pose (zero weights, bias q = (1, 0, 0, 0)) [ours]; ``"default"``:
            PyTorch's default init, as the [ELO] code (random rotations of 70-170 deg at first).

    Temporal Interaction and Update (Section III-D):
        use_tiu: TIU on; off = the coarsest pose from the cost-volume head and q^re = q^0.
        history_len: T_h, frames kept in the MFB and MPB [paper: 30].
        tiu_dim: width of the pose-history encoders (MHSA + LSTM) [ours].
        tiu_heads: heads of the MHSA and of the MHCA over the MFB [ours].
        tiu_hidden: hidden width of the TIU MLP heads [ours].
        tiu_update: Eq. 6-7 read ``"direct"`` (the MLPs output (q^re, t^re), as written) or
            ``"residual"`` (they output a correction composed onto (q^0, t^0)) or ``"anchored"``
            (that correction less the MLPs' output for zero motion and the same history, so a
            learned bias cancels; dvlo4d/model/temporal.py) [ours].
        tiu_activation: hidden activation of the TIU MLPs of Eq. 4-7, ``"leaky_relu"`` (slope
            0.1, DVLO's fusion MLPs) or ``"relu"``; with ReLU the rotation MLPs lost every hidden
            unit in short CPU runs (the coarsest rotation became a constant) [ours].

    Memory/speed:
        activation_checkpointing: recompute the per-level blocks in the backward pass
            (``torch.utils.checkpoint``) to fit batch 8 at paper size on a 24 GB card.
    """

    # one line per field, not formatted: its trailing comment is its docs/CONFIG.md entry (dvlo4d.config.reference)
    # fmt: off

    # point encoder
    strides: list[list[int]] = field(default_factory=lambda: [[4, 8], [2, 2], [2, 2], [1, 2]])
    channels: list[int] = field(default_factory=lambda: [16, 32, 64, 128])
    sa_hidden: list[list[int]] = field(default_factory=lambda: [[8, 8], [16, 16], [32, 32], [64, 64]])
    sa_windows: list[list[int]] = field(default_factory=lambda: [[9, 15], [7, 11], [5, 9], [5, 9]])
    sa_k: list[int] = field(default_factory=lambda: [32, 32, 16, 16])
    sa_radius: list[float] = field(default_factory=lambda: [0.75, 3.0, 6.0, 12.0])
    wrap_azimuth: bool = True
    fov_up_deg: float = 2.0
    fov_down_deg: float = -24.8
    # image encoder
    image_channels: list[int] = field(default_factory=lambda: [16, 32, 64, 128])
    image_strides: list[list[int]] = field(default_factory=lambda: [[2, 3], [1, 2], [1, 2], [1, 2]])
    # sparse query fusion
    fusion: str = "query"  # "query" (Sparse Query Fusion), "attention", "cnn", "clustering", "none"
    sqf_heads: int = 4
    sqf_points: int = 4
    fusion_window: int = 7
    cluster_region: list[int] = field(default_factory=lambda: [8, 27])
    num_cameras: int = 1
    fusion_max_depth: float = 70.4
    # attentive cost volume, masks, up-convolution, pose heads
    cost_dim: int = 64
    cost_hidden: int = 128
    cost_init_window: list[int] = field(default_factory=lambda: [5, 35])
    cost_init_k: int = 32
    cost_windows: list[list[int]] = field(default_factory=lambda: [[11, 41], [7, 25], [5, 15]])
    cost_k: int = 6
    cost_patch_window: list[int] = field(default_factory=lambda: [3, 5])
    cost_patch_k: int = 4
    cost_radius: list[float] = field(default_factory=lambda: [1.0, 2.0, 4.5])
    cost_query_radius: float = 100.0
    fine_cost_target: str = "level"
    fine_cost_window: list[int] = field(default_factory=lambda: [5, 17])
    up_window: list[int] = field(default_factory=lambda: [7, 15])
    up_k: int = 8
    up_radius: list[float] = field(default_factory=lambda: [3.0, 6.0, 9.0])
    head_hidden: int = 256
    head_dropout: float = 0.5
    pose_solver: str = "regression"
    solver_damping: float = 1.0e-3
    solver_prior: str = "identity"
    solver_iterations: int = 1
    solver_gate: float = 1.0
    solver_window: list[int] = field(default_factory=lambda: [5, 17])
    solver_normal_window: list[int] = field(default_factory=lambda: [3, 9])
    photometric_weight: float = 0.0
    photometric_kernel: float = 0.5
    photometric_strides: list[int] = field(default_factory=list)
    photometric_threshold: float = 0.05
    pose_init: str = "identity"
    # temporal interaction and update (switches of Table VI's TIU row and Table VIII's T_h)
    use_tiu: bool = True
    history_len: int = 30  # T_h
    tiu_dim: int = 64
    tiu_heads: int = 4
    tiu_hidden: int = 256
    tiu_update: str = "residual"
    tiu_activation: str = "leaky_relu"
    # memory
    activation_checkpointing: bool = False
    # fmt: on

    @property
    def num_levels(self) -> int:
        return len(self.strides)

    @classmethod
    def from_any(cls, cfg: ModelConfig | Mapping[str, Any]) -> ModelConfig:
        """A validated :class:`ModelConfig` from itself (checked unless :attr:`validated`), an
        omegaconf node or a plain mapping.

        A mapping missing keys is read as a stored (checkpoint) config: the keys of
        :data:`LEGACY_MODEL_VALUES` get their legacy values, every other key its default.
        """
        if not isinstance(cfg, ModelConfig):
            try:  # omegaconf DictConfig (structured or not): plain container first
                from omegaconf import DictConfig, OmegaConf

                if isinstance(cfg, DictConfig):
                    cfg = OmegaConf.to_container(cfg, resolve=True)  # type: ignore[assignment]
            except ImportError:  # pragma: no cover - omegaconf is a dependency
                pass
            names = {f.name for f in fields(cls)}
            unknown = set(cfg) - names
            if unknown:
                raise ValueError(f"model config: unknown keys {sorted(unknown)}")
            cfg = cls(**with_legacy_defaults(cfg))
        if not cfg.validated:
            cfg.validate()
        return cfg

    def _values(self) -> tuple:
        return tuple(repr(getattr(self, f.name)) for f in fields(self))

    @property
    def validated(self) -> bool:
        """True when :meth:`validate` passed these very values (a typed config of
        :func:`dvlo4d.config.load_config`): the network then takes them without a second check."""
        return self.__dict__.get("_passed") == self._values()

    def photometric_stride(self, level: int) -> int:
        """The box filter of the photometric terms at refinement level ``level`` (0 = finest)."""
        return self.photometric_strides[level] if self.photometric_strides else 2**level

    def validate(self) -> None:
        """Raise ``ValueError`` naming every value out of range (:func:`range_problems`), else the
        first inconsistent field. The one place that checks the ``model`` keys: ``dvlo4d config``
        and ``load_config`` report through it (:mod:`dvlo4d.config.checks`), once per config."""
        self._check()
        self.__dict__["_passed"] = self._values()  # not a field: no part of equality or asdict

    def _check(self) -> None:
        problems = range_problems({f.name: getattr(self, f.name) for f in fields(self)})
        if problems:
            raise ValueError("; ".join(problems))
        L = self.num_levels
        if L < 2:
            raise ValueError("model.strides: at least two levels are needed")
        per_level = {
            "channels": self.channels,
            "sa_hidden": self.sa_hidden,
            "sa_windows": self.sa_windows,
            "sa_k": self.sa_k,
            "sa_radius": self.sa_radius,
            "image_channels": self.image_channels,
            "image_strides": self.image_strides,
        }
        for name, value in per_level.items():
            if len(value) != L:
                raise ValueError(f"model.{name}: {len(value)} entries for {L} levels")
        for name in ("cost_windows", "cost_radius", "up_radius"):
            if len(getattr(self, name)) != L - 1:
                raise ValueError(f"model.{name}: needs {L - 1} entries (levels 0..L-2)")
        if self.pose_solver not in POSE_SOLVERS:
            raise ValueError(f"model.pose_solver: one of {', '.join(POSE_SOLVERS)}, got {self.pose_solver!r}")
        if self.solver_gate <= 0:
            raise ValueError(f"model.solver_gate: must be > 0 metres, got {self.solver_gate}")
        if self.solver_prior not in ("identity", "head"):
            raise ValueError(f"model.solver_prior: 'identity' or 'head', got {self.solver_prior!r}")
        if self.solver_prior == "head" and self.pose_solver != "point_to_plane":
            raise ValueError(
                f"model.solver_prior: 'head' is the point-to-plane solver's prior; model.pose_solver is "
                f"{self.pose_solver!r} (set model.solver_prior=identity or model.pose_solver=point_to_plane)"
            )
        if self.solver_damping <= 0:
            raise ValueError(f"model.solver_damping: must be > 0, got {self.solver_damping}")
        if self.photometric_weight < 0 or self.photometric_kernel <= 0 or self.photometric_threshold <= 0:
            raise ValueError(
                "model.photometric_weight must be >= 0, model.photometric_kernel and model.photometric_threshold > 0"
            )
        if self.photometric_strides and (len(self.photometric_strides) != L - 1 or min(self.photometric_strides) < 1):
            raise ValueError(f"model.photometric_strides: {L - 1} strides >= 1 (levels 0..L-2), or none")
        if self.photometric_weight > 0 and self.pose_solver != "point_to_plane":
            raise ValueError("model.photometric_weight: the photometric terms join the point_to_plane solver's steps")
        if self.solver_iterations < 1:
            raise ValueError(f"model.solver_iterations: must be >= 1, got {self.solver_iterations}")
        if self.fine_cost_target not in ("level", "input"):
            raise ValueError(f"model.fine_cost_target: 'level' or 'input', got {self.fine_cost_target!r}")
        if len(self.fine_cost_window) != 2 or min(self.fine_cost_window) < 1:
            raise ValueError(f"model.fine_cost_window: [rows, cols] >= 1, got {self.fine_cost_window}")
        if self.pose_init not in ("identity", "default"):
            raise ValueError(f"model.pose_init: 'identity' or 'default', got {self.pose_init!r}")
        if self.tiu_update not in ("direct", "residual", "anchored"):
            raise ValueError(f"model.tiu_update: 'direct', 'residual' or 'anchored', got {self.tiu_update!r}")
        if self.tiu_activation not in ("leaky_relu", "relu"):
            raise ValueError(f"model.tiu_activation: 'leaky_relu' or 'relu', got {self.tiu_activation!r}")
        if self.fusion not in FUSION_STRATEGIES:
            raise ValueError(f"model.fusion: one of {', '.join(FUSION_STRATEGIES)}, got {self.fusion!r}")
        if self.fusion_window < 1 or len(self.cluster_region) != 2 or min(self.cluster_region) < 1:
            raise ValueError("model.fusion_window / model.cluster_region: positive sizes, cluster_region [rows, cols]")
        if self.fusion in ("query", "attention"):
            for c in self.channels:
                if c % self.sqf_heads:
                    raise ValueError(f"model.sqf_heads: {self.sqf_heads} does not divide {c} channels")
        if self.tiu_dim % self.tiu_heads or self.cost_dim % self.tiu_heads:
            raise ValueError("model.tiu_heads: must divide tiu_dim and cost_dim")
        if self.num_cameras < 1:
            raise ValueError("model.num_cameras: N_c must be >= 1")
        if self.history_len < 1:
            raise ValueError("model.history_len: T_h must be >= 1")
        if not self.fov_down_deg < self.fov_up_deg:
            raise ValueError("model.fov_down_deg: must be below fov_up_deg")
