"""Configuration: the toy world that makes the data, and the model presets `tiny` and `paper`.

Everything is a frozen dataclass with commented fields (nanoGPT style). There are no globals, registries or
string-eval tricks: a preset is a function that returns a config, and `dataclasses.replace` makes a variant
(e.g. an ablation). `to_dict` / `from_dict` round-trip a config through JSON so that a checkpoint or a data
manifest can carry the exact settings that produced it.

Frames and units used throughout minidetra
------------------------------------------
* Ego frame of the last LiDAR sweep (t = 0): x forward, y left, z up, origin on the ground below the ego
  vehicle's centre. Metres, radians (counter-clockwise from +x), seconds.
* Time axis of the query/pose volumes: T = 1 + T_future steps; index 0 is the present (detection) and
  1..T_future are the 2 Hz future waypoints at 0.5 s, 1.0 s, ..., 5.0 s.

Shape legend (used in comments everywhere): B batch, P points, N objects/queries, F modes, T time steps,
d width, M map tokens, K neighbours, H LiDAR sweeps, C channels, L x W BEV grid.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any


# --------------------------------------------------------------------------------------------------------
# The toy world (SPEC §5). These settings are written into every data manifest.
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WorldConfig:
    roi_half: float = 25.6            # targets are vehicles with |x|, |y| <= roi_half (metres, ego frame)
    map_half: float = 60.0            # lanes are kept within this half-extent around the ego (t = 0 frame);
                                      # future waypoints beyond it are invalid (the vehicle left the map)
    num_sweeps: int = 5               # H: LiDAR sweeps of history
    sweep_dt: float = 0.1             # seconds between sweeps (10 Hz)
    future_steps: int = 10            # T_future: 2 Hz waypoints over 5 s
    future_dt: float = 0.5            # seconds between future waypoints
    sim_dt: float = 0.1               # simulator integration step (seconds)
    warmup: float = 3.0               # seconds simulated before the first sweep, so traffic looks natural
    world_half: float = 150.0         # roads reach this far from the world origin (m); the exported map is
                                      # cut to map_half around the ego, so the ego's 5 s future stays on roads
    # LiDAR (a roof sensor, ray-cast)
    lidar_height: float = 1.8         # sensor height above the ground (m)
    lidar_beams: int = 12             # beams in elevation, evenly spaced (1 deg apart by default)
    lidar_elev_min_deg: float = -9.0
    lidar_elev_max_deg: float = 2.0
    lidar_azimuth_steps: int = 300    # rays per revolution (1.2 deg); a car 20 m away gets ~20-70 points a sweep
    lidar_max_range: float = 40.0     # metres
    lidar_range_noise: float = 0.02   # std of Gaussian range noise (m)
    lidar_dropout: float = 0.1        # probability that a ray returns nothing
    keep_half: float = 32.0           # points outside |x|,|y| <= keep_half are not stored (saves space)
    # traffic
    min_vehicles: int = 6             # other vehicles per world (besides the ego), about 20 % of them parked;
    max_vehicles: int = 18            # drawn uniformly in [min, max], placed near the ego (a few may not fit)
    dynamic_threshold: float = 1.0    # an object is "dynamic" when it moves more than this over the horizon (m)

    @property
    def sweep_times(self) -> tuple[float, ...]:
        """Time offsets of the H sweeps relative to the last one, oldest first (seconds, <= 0)."""
        return tuple(round(-(self.num_sweeps - 1 - h) * self.sweep_dt, 6) for h in range(self.num_sweeps))


# --------------------------------------------------------------------------------------------------------
# The model (SPEC §2). `paper` holds the paper's sizes (AV2 settings); `tiny` shrinks them to train on 2 CPU
# cores. Every field that differs says so in `tiny()`.
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LidarEncoderConfig:
    roi_half: float = 40.0            # BEV grid covers [-roi_half, roi_half] in x and y (m)
    voxel_size: float = 0.1           # m; L = W = 2 * roi_half / voxel_size
    point_features: int = 4           # (x, y, z, t)
    channels: int = 128               # C
    pointnet_hidden: int = 32         # width of the per-point MLP's hidden layer
    dynamic_kernels: int = 4          # K kernels mixed by attention in dynamic convolution (Chen et al. 2020)
    se_reduction: int = 4             # squeeze-and-excitation bottleneck ratio
    dropout: float = 0.1              # dropout in each residual layer
    num_res_layers: int = 10          # residual layers; 0, 2, 4 downsample; outputs after 1, 3, 9 are kept
    deform_heads: int = 8             # multi-scale deformable attention (fusion of the 3 scales)
    deform_points: int = 4            # sampling points per head per level
    point_offsets: bool = True        # append each point's offset from its voxel centre (VoxelNet); not in paper
    dynamic_reduction: int = 4        # hidden width ratio of dynamic conv's attention MLP (Chen et al.: 4)
    dynamic_temperature: float = 1.0  # softmax temperature of dynamic conv (Chen et al. anneal 30 -> 1)
    fusion_ffn_mult: int = 4          # FFN width (x C) of the deformable fusion layer; the paper leaves it open

    @property
    def grid_size(self) -> int:
        return int(round(2 * self.roi_half / self.voxel_size))


@dataclass(frozen=True)
class MapEncoderConfig:
    node_spacing: float = 3.0         # lane graph nodes every 3 m along centrelines
    width: int = 128                  # d of map tokens
    num_layers: int = 4               # graph message-passing layers
    node_radius: float = 60.0         # lane nodes farther than this from the ego (a disc) are dropped


@dataclass(frozen=True)
class ModelConfig:
    name: str = "paper"
    lidar: LidarEncoderConfig = field(default_factory=LidarEncoderConfig)
    map: MapEncoderConfig = field(default_factory=MapEncoderConfig)
    d: int = 128                      # query width
    num_queries: int = 400            # N (AV2)
    num_modes: int = 6                # F
    future_steps: int = WorldConfig.future_steps   # T_future; T = 1 + future_steps (the data's, checked on load)
    future_dt: float = WorldConfig.future_dt       # seconds between future waypoints (the data's)
    num_blocks: int = 3               # B refinement blocks
    heads: int = 8                    # attention heads in the refinement transformer
    ffn_mult: int = 4                 # FFN hidden = ffn_mult * d
    dropout: float = 0.0
    lidar_offsets: int = 4            # l: deformable sampling offsets per query (LiDAR cross-attention)
    map_neighbours: int = 4           # k nearest map tokens (map cross-attention)
    header_channels: int = 128        # FPN / header width
    header_tower_layers: int = 4      # conv layers in each header tower
    nms_iou: float = 0.1
    pre_nms_topk: int = 1000          # header pixels per scene that enter NMS (the paper does not say)
    # a header branch that says which end of each box is the front (not in the paper; model/header.py). On in
    # tiny (and av2); results/direction_head/README.md measures it against tiny without it
    direction_head: bool = False
    # attention order inside a block; letters: L LiDAR, M map, T time, F mode, O object
    attention_order: str = "LMTFO"
    # ablation switches (paper Table 4 and supplementary tables)
    refine: bool = True               # False: every block is fed P^(0) (no pose refinement)
    lidar_attention: str = "deformable"   # one of LIDAR_ATTENTIONS
    map_attention: str = "knn"            # one of MAP_ATTENTIONS
    pose_init: str = "header"             # one of POSE_INITS
    query_modes: int | None = None        # F of the *query volume* (None: = num_modes); 1 for the F = 1 ablation
    query_time: int | None = None         # T of the *query volume* (None: = 1 + future_steps); 1 for T = 1

    def __post_init__(self) -> None:
        _check_choice("lidar_attention", self.lidar_attention, LIDAR_ATTENTIONS)
        _check_choice("map_attention", self.map_attention, MAP_ATTENTIONS)
        _check_choice("pose_init", self.pose_init, POSE_INITS)

    @property
    def T(self) -> int:
        return 1 + self.future_steps


# The string options of a config, checked here once (when a config is made, `dataclasses.replace` included):
LIDAR_ATTENTIONS = ("deformable", "global", "none")    # LiDAR cross-attention (model/lidar_attention.py)
MAP_ATTENTIONS = ("knn", "global", "none")              # map cross-attention (model/map_attention.py)
POSE_INITS = ("header", "grid")                         # where the initial poses come from (model/detra.py)
PRECISIONS = ("fp32", "bf16")                           # TrainConfig.precision (minidetra/devices.py)


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}")


@dataclass(frozen=True)
class LossConfig:
    alpha: float = 0.1                # weight of L_for
    beta: float = 0.01                # weight of L1 in L_det
    gamma: float = 0.1                # weight of gIoU in L_det
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    tp_iou: float = 0.5               # forecasting loss only for matches with IoU > tp_iou
    # weight of an L1 term on the header's boxes in L_init (not in the paper: 0 is its L_init = focal + IoU). The
    # IoU loss cannot tell (l, w, theta) from (w, l, theta + pi/2); see minidetra/losses/init_loss.py.
    init_l1: float = 0.0
    # weight of the L1 term on the direction branch of the header (only when ModelConfig.direction_head; not in
    # the paper): minidetra/losses/init_loss.py
    init_direction: float = 1.0
    # Hungarian matching cost weights (the paper does not give them): focal class cost + L1 + (-gIoU).
    # L1 is in metres on (x, y, l, w) plus sin/cos of theta, so 0.2 makes a 5 m offset cost about as much
    # as the whole range of the gIoU term.
    match_cls: float = 1.0
    match_l1: float = 0.2
    match_giou: float = 1.0


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 240_000
    batch_size: int = 16
    lr: float = 8e-4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    log_every: int = 10
    ckpt_every: int = 1000
    seed: int = 0
    # scene augmentation (minidetra.data.augment); the paper describes none, so the `paper` preset has it off
    augment_rotate: bool = False      # rotate every training scene about the ego by an angle ~ U[-pi, pi)
    augment_reflect: bool = False     # mirror it (y -> -y) with probability 0.5 (left-hand traffic)
    augment_quarter: float = 0.0      # share of the rotated scenes turned by a multiple of pi/2 instead (no crop)
    # "fp32" or "bf16": bf16 autocasts the forward pass (minidetra.devices; boxes, losses, metrics stay fp32). It is
    # part of the config because it changes the numbers a run produces. The device is not: a checkpoint must load
    # and a run must resume on any machine (a CUDA run on a laptop's CPU), and where a run computes is not what it is.
    precision: str = "fp32"

    def __post_init__(self) -> None:
        _check_choice("precision", self.precision, PRECISIONS)
        if not 0.0 <= self.augment_quarter <= 1.0:
            raise ValueError(f"augment_quarter must lie in [0, 1], got {self.augment_quarter}")


@dataclass(frozen=True)
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


@dataclass(frozen=True)
class MetricsConfig:
    """Settings of the metrics (`minidetra.metrics`). `from_config` makes them follow a model's RoI and waypoints."""
    roi_half: float = WorldConfig.roi_half        # occupancy grid covers [-roi_half, roi_half]^2 (m)
    occ_cell: float = 0.4             # occupancy cell size (m); the paper uses its 0.1 m LiDAR grid
    occ_thresholds: int = 100         # OccAP thresholds evenly spaced in [0, 1]
    ap_ious: tuple[float, ...] = (0.3, 0.5, 0.7)    # detection AP thresholds
    forecast_iou: float = 0.5         # true positives of the forecasting metrics
    target_recall: float = 0.8        # recall that fixes the forecasting operating point
    miss_threshold: float = 2.0       # metres; a miss is FDE > miss_threshold
    traj_ious: tuple[float, ...] = (0.5, 0.7)       # TrajAP detection IoU thresholds
    traj_horizons: tuple[float, ...] = (3.0, 5.0)   # TrajAP horizons (s)
    future_dt: float = WorldConfig.future_dt      # seconds between future waypoints
    sweep_dt: float = WorldConfig.sweep_dt        # seconds between history sweeps (current speed in TrajAP)

    @classmethod
    def from_config(cls, cfg: "Config | ModelConfig | MetricsConfig | None") -> "MetricsConfig":
        """The settings for a model: its BEV RoI and waypoint spacing (None: the defaults; a MetricsConfig: itself)."""
        if cfg is None or isinstance(cfg, MetricsConfig):
            return cfg or cls()
        model = cfg.model if isinstance(cfg, Config) else cfg
        if not isinstance(model, ModelConfig):
            raise TypeError(f"MetricsConfig.from_config takes a Config, ModelConfig or MetricsConfig, not {type(cfg)}")
        return cls(roi_half=model.lidar.roi_half, future_dt=model.future_dt)


def waypoint_mismatch(model: ModelConfig, world: WorldConfig) -> str | None:
    """Why a model cannot be trained or scored on data made with `world` (other future waypoints), or None."""
    if (model.future_steps, model.future_dt) == (world.future_steps, world.future_dt):
        return None
    return (f"the data's futures have {world.future_steps} waypoints every {world.future_dt:g} s, the model's "
            f"{model.future_steps} every {model.future_dt:g} s")


def paper() -> Config:
    """The paper's sizes (Argoverse 2 settings, supplementary §A)."""
    return Config()


def tiny() -> Config:
    """Sizes that train on 2 CPU cores. Differences from the paper, and why:

    * RoI 51.2 m instead of 80 m and voxels of 0.4 m instead of 0.1 m (grid 128 x 128 instead of 800 x 800):
      the toy world's targets live within 25.6 m of the ego, and a 128-cell grid keeps a forward+backward pass
      well under a second.
    * C = 48 LiDAR/header channels and K = 2 dynamic-conv kernels instead of 128 and 4, d = 64 instead of 128
      (keeps the shipped checkpoint under 10 MB); N = 16 queries instead of 400 (the toy world's scenes hold at
      most 15 vehicles; results/queries_16/README.md: a step costs 1.4x less than with the 32 of before, for the
      same quality at the same steps).
    * Fewer heads and graph layers; batch 4 and 5000 steps instead of batch 16 and 240k steps (the minutes the
      32-query recipe spent on 3500).
    * Training scenes are rotated about the ego at random (`TrainConfig.augment_rotate`), a quarter of them by a
      multiple of 90 degrees (`augment_quarter`); the paper uses no augmentation that it describes.
    * L_init has an L1 term on the header's boxes (`LossConfig.init_l1` = 0.2, the paper's L_init has none): on
      rotated scenes the IoU loss alone let the header swap length and width and turn the heading by 90 degrees
      for cars along the ego's y axis (minidetra/losses/init_loss.py).
    * The header has a direction branch (`ModelConfig.direction_head`, its L1 term `LossConfig.init_direction` =
      0.2): no loss on the rectangle can turn a box that points backwards, and without the branch 38 % of the
      moving cars got one (model/header.py, results/direction_head/README.md).
    """
    lidar = LidarEncoderConfig(roi_half=WorldConfig.roi_half, voxel_size=0.4, channels=48, pointnet_hidden=32,
                               dynamic_kernels=2, se_reduction=4, dropout=0.1, deform_heads=4, deform_points=4)
    mapc = MapEncoderConfig(width=64, num_layers=3, node_radius=40.0)
    model = ModelConfig(name="tiny", lidar=lidar, map=mapc, d=64, num_queries=16, num_modes=6,
                        future_steps=10, num_blocks=3, heads=4, ffn_mult=2, header_channels=48,
                        header_tower_layers=2, pre_nms_topk=256, direction_head=True)
    # The shipped checkpoint trains on 2048 generated scenes, each batch randomly rotated about the ego (the toy
    # world's traffic runs mostly along the ego's road; without rotation the detector only knows cars along x):
    # checkpoints/tiny/README.md. Every 2nd step is logged, so that a test can replay the first logged steps in a
    # few seconds.
    train = TrainConfig(steps=5000, batch_size=4, lr=8e-4, weight_decay=1e-4, grad_clip=1.0,
                        log_every=2, ckpt_every=250, seed=0, augment_rotate=True, augment_quarter=0.25)
    return Config(model=model, loss=LossConfig(init_l1=0.2, init_direction=0.2), train=train)


def av2() -> Config:
    """`tiny`'s sizes on Argoverse 2 data (`python -m minidetra convert-av2`), with the paper's 80 m x 80 m RoI.

    Differences from `tiny`, and why:
    * RoI 80 m (roi_half 40 m, the paper's AV2 setting) and voxels of 0.5 m instead of 0.4 m: 80 / 0.4 = 200 cells
      is not divisible by 16, as the backbone needs; 0.5 m gives a 160 x 160 grid (1.6 x tiny's cells).
    * Map nodes kept within 60 m of the ego instead of 40 m (the paper preset's value): the RoI's corners lie
      56.6 m away.
    * N = 100 queries instead of 16: the 80 m RoI is 2.4 x tiny's area, and a real street holds more vehicles
      (the bundled AV2 sample: 16 per scene, where the toy world has about 5); the paper uses 400.
    """
    base = tiny()
    lidar = dataclasses.replace(base.model.lidar, roi_half=40.0, voxel_size=0.5)
    mapc = dataclasses.replace(base.model.map, node_radius=60.0)
    model = dataclasses.replace(base.model, name="av2", lidar=lidar, map=mapc, num_queries=100)
    return dataclasses.replace(base, model=model)


PRESETS = {"tiny": tiny, "paper": paper, "av2": av2}


def get_config(name: str) -> Config:
    """Return the named preset ('tiny' or 'paper')."""
    if name not in PRESETS:
        raise ValueError(f"unknown config preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]()


def to_dict(cfg: Any) -> dict:
    """A JSON-ready dict of a (nested) config dataclass."""
    return dataclasses.asdict(cfg)


def from_dict(cls: type, data: dict) -> Any:
    """Inverse of `to_dict` for the dataclasses in this file; unknown keys are an error (not ignored). A field
    whose type is a config dataclass is read as one (from the type hints: no table to keep by hand), and a
    field's old name (`RENAMED`) is read as its new one, so checkpoints and records written before a rename load."""
    renamed = RENAMED.get(cls.__name__, {})
    data = {renamed.get(key, key): value for key, value in data.items()}
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    kwargs = {}
    for key, value in data.items():
        sub = hints[key]
        kwargs[key] = from_dict(sub, value) if dataclasses.is_dataclass(sub) else value
    return cls(**kwargs)


# Fields renamed since files were first written with them: {class name: {old name: new name}}.
RENAMED = {
    "MapEncoderConfig": {"map_half": "node_radius"},    # a disc's radius, not the world's square half-size
}
