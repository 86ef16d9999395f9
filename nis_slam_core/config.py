"""The one typed configuration of NIS-SLAM: dataclasses, loaded from and saved to YAML.

The CLI, the ROS nodes and the tests all build a :class:`SlamConfig`. Defaults are the paper's
(Implementation Details); ``configs/*.yaml`` hold the per-dataset overrides. Unknown keys and
wrongly typed values are errors, never silently ignored, and so are values out of range: each
section's ``validate`` (run when it is made and after every load or override) checks its own
fields, so a negative iteration count or a zero keyframe interval is refused with the field's
name instead of failing deep inside a run (or allocating without bound: sizes are capped).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml


class ConfigError(ValueError):
    """A configuration file or override does not match the schema."""


MAX_CLASSES = 1024
"""Most semantic classes a map may have (the decoder's output layer grows with the count)."""


@dataclass(frozen=True)
class Bound:
    """Allowed range of a numeric field: ``lo <= value`` (``lo < value`` when ``open_lo``),
    ``value <= hi``; None = unbounded. Floats must also be finite."""

    lo: float | None = None
    hi: float | None = None
    open_lo: bool = False

    def check(self, value: float, where: str) -> None:
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{where}: must be a finite number, got {value}")
        if self.lo is not None and (value <= self.lo if self.open_lo else value < self.lo):
            raise ConfigError(f"{where}: must be {'>' if self.open_lo else '>='} {self.lo}, got {value}")
        if self.hi is not None and value > self.hi:
            raise ConfigError(f"{where}: must be <= {self.hi}, got {value}")


POSITIVE = Bound(0, open_lo=True)
NON_NEGATIVE = Bound(0)
COUNT = Bound(1)  # at least one


def _check_fields(obj: Any, where: str, bounds: dict[str, Bound]) -> None:
    """Check the named fields of ``obj`` against their bounds (``where``: its config path)."""
    for name, bound in bounds.items():
        bound.check(getattr(obj, name), f"{where}.{name}" if where else name)


class Validated:
    """A config section whose fields are range-checked when it is made and by ``validate``."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self, where: str = "") -> None:
        """Raise ConfigError naming the first field out of range (``where``: the section path)."""


@dataclass
class EncodingConfig(Validated):
    """Spatial feature encoding of 3-D points (paper Sec. Tetrahedron-based Representation)."""

    kind: Literal["permutohedral", "hashgrid"] = "permutohedral"  # "hashgrid" = cube ablation
    n_levels: int = 16
    n_features: int = 2  # per level
    log2_hashmap_size: int = 16  # at most 2**this table entries per level
    # "scene": coarse levels get only the entries their vertices in the map box need
    # (encoding/levels.py); "uniform": every level 2**log2_hashmap_size (the paper's layout)
    table_sizing: Literal["scene", "uniform"] = "scene"
    finest_scale: float = 0.02  # metres: lattice scale of the finest level (see permutohedral.py)
    coarsest_scale: float = 1.0  # metres
    backend: Literal["auto", "reference", "compiled"] = "auto"
    n_frequencies: int = 8  # positional encoding frequencies -> 6 * n = 48 channels

    def validate(self, where: str = "encoding") -> None:
        _check_fields(self, where, {
            "n_levels": Bound(1, 32), "n_features": Bound(1, 16), "log2_hashmap_size": Bound(4, 26),
            "finest_scale": POSITIVE, "coarsest_scale": POSITIVE, "n_frequencies": Bound(0, 32)})
        if self.coarsest_scale < self.finest_scale:
            raise ConfigError(f"{where}.coarsest_scale ({self.coarsest_scale}) must be >= finest_scale "
                              f"({self.finest_scale})")


@dataclass
class ModelConfig(Validated):
    """Decoder sizes (paper: 2 FC layers, 32 wide; SDF + 15-d latent)."""

    hidden_dim: int = 32
    latent_dim: int = 15
    truncation: float = 0.05  # metres; the SDF output is in units of this distance
    seed: int = 0

    def validate(self, where: str = "model") -> None:
        _check_fields(self, where, {"hidden_dim": Bound(1, 1024), "latent_dim": Bound(0, 1024),
                                    "truncation": POSITIVE, "seed": NON_NEGATIVE})


@dataclass
class RenderConfig(Validated):
    """SDF volume rendering (paper Sec. SDF-based Volume Rendering)."""

    n_uniform: int = 32  # M_c samples between near and far (tracking's "render" modes; mapping: below)
    n_surface: int = 11  # M_f samples around the measured depth
    # metres: half-width of the near-surface sample interval (the paper gives none). Samples
    # out to one truncation (0.05) reach where single-ray targets overstate the distance most
    # (another surface near the ray, oblique incidence) and leave the zero level behind
    # observed surfaces; half of them within +- surface_inner_range keeps the band covered
    # and the level in place (tests/core/test_sdf_bias.py, benchmarks/bench_sdf_bias.py).
    surface_range: float = 0.05
    surface_inner_range: float = 0.015  # metres; > 0: half of the M_f samples from +- this (sample_depths)
    near: float = 0.1  # metres
    far: float = 5.0  # metres; also the largest depth used
    delta: float = 0.005  # metres: width of the Gaussian bell weight exp(-sdf^2 / delta^2)
    # Mapping rays: M_c and where their stratified samples end for a ray with a measured depth:
    # "far" (the paper's [near, far]) or "depth" ([near, depth + surface_range]). Samples
    # behind the depth-guided band carry no weight and no loss reaches them, so ending the
    # stratified ones at the measured depth keeps the density where it counts with fewer
    # samples per ray (benchmarks/bench_mapping_step.py counts them). In front of the band
    # they only feed the free-space term, and 8 of them per ray give the mesh quality of 16
    # (benchmarks/bench_mapping.py).
    mapping_n_uniform: int = 8
    mapping_uniform_span: Literal["far", "depth"] = "depth"

    def validate(self, where: str = "render") -> None:
        _check_fields(self, where, {"n_uniform": Bound(1, 1024), "n_surface": Bound(0, 1024),
                                    "mapping_n_uniform": Bound(1, 1024),
                                    "surface_range": POSITIVE, "surface_inner_range": NON_NEGATIVE,
                                    "near": NON_NEGATIVE, "far": POSITIVE, "delta": POSITIVE})
        if self.far <= self.near:
            raise ConfigError(f"{where}.far ({self.far}) must be > near ({self.near})")


@dataclass
class LossConfig(Validated):
    """Loss weights lambda_1..6 (paper Sec. Objective Functions).

    The paper lists free space 1e3 and SDF 10; with L_sdf in metres^2 as the paper writes it,
    that ordering leaves the surface nearly unconstrained (tests/core/test_mapping.py's wall:
    2.2 cm median depth error) while the swapped pair, which is also Co-SLAM's Replica setting
    that NIS-SLAM builds on, fits it to 1.7 mm. So the defaults are free space 10, SDF 1000.
    """

    color: float = 5.0
    depth: float = 0.1
    free_space: float = 10.0
    sdf: float = 1000.0
    semantic: float = 1.0
    smoothness: float = 1e-6
    fusion_alpha: float = 1.0  # alpha: weight of the multi-view fused target in L_sem
    smoothness_points: int = 512  # points in the small random regions of L_reg
    smoothness_epsilon: float = 0.02  # metres: perturbation of L_reg
    # The distance s of a ray sample to the surface in L_sdf (target s / tr within |s| <= tr)
    # and L_fs (s > tr): "projective" is the paper's D - z along the optical axis; "normal"
    # multiplies it by k = |n . (x, y, 1)| (n the depth map's surface normal at the pixel),
    # the distance to the surface's tangent plane. The projective distance is an upper bound
    # of the true one (1 / cos too long at oblique incidence, and blind to other surfaces
    # near the ray), which leaves the zero level slightly behind observed surfaces; "normal"
    # removes most of that bias (benchmarks/bench_sdf_bias.py) but did not give better
    # tracking or meshes, so the paper's stays the default.
    sdf_distance: Literal["projective", "normal"] = "projective"
    sdf_min_scale: float = 0.2  # "normal": lower clamp of k (grazing rays, noisy normals)

    def validate(self, where: str = "loss") -> None:
        _check_fields(self, where, {name: NON_NEGATIVE for name in (
            "color", "depth", "free_space", "sdf", "semantic", "smoothness", "fusion_alpha", "smoothness_points")})
        _check_fields(self, where, {"smoothness_epsilon": POSITIVE, "sdf_min_scale": Bound(0, 1, open_lo=True)})


@dataclass
class OptimConfig(Validated):
    """Adam settings (paper: lr 0.01, betas (0.9, 0.999), eps 1e-15)."""

    lr: float = 0.01
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-15

    def validate(self, where: str = "optim") -> None:
        _check_fields(self, where, {"lr": POSITIVE, "beta1": Bound(0, 0.999999), "beta2": Bound(0, 0.999999),
                                    "eps": POSITIVE})


@dataclass
class MappingConfig(Validated):
    """Keyframe bundle adjustment (paper Sec. Mapping)."""

    iterations: int = 100  # per mapping step (Replica 100, ScanNet 50)
    first_frame_iterations: int = 500
    rays: int = 2048  # M_m rays per iteration, drawn from the keyframe ray database
    keyframe_every: int = 5  # k: a keyframe and a BA step every k frames
    rays_per_keyframe: int = 2048  # ray subset stored per keyframe (Co-SLAM style)
    # The paper's joint pose refinement: Adam steps on the keyframe poses with the rendering
    # loss. Off: each mapping step starts a fresh pose optimiser, whose first steps move every
    # pose by about pose_lr per iteration whatever the gradient, and the SDF tracker's
    # keyframe poses are better than what those steps make of them: without, the real
    # sequences of benchmarks/bench_tracking.py (its "sdf-ba" mode beside "sdf") track better
    # and its synthetic ones as well or better.
    optimize_poses: bool = False
    # Adam learning rate of the keyframe pose corrections (the paper gives none); larger rates
    # walk correct keyframe poses off (benchmarks/bench_sdf_bias.py --optimize-poses).
    pose_lr: float = 1e-4
    mesh_voxel_size: float = 0.02  # metres: marching-cubes grid spacing of the output meshes
    map_half_extent: float = 6.0  # metres: map box = first camera position +- this (if no bounds given)
    # How an iteration renders and differentiates: "fused" = the compiled CPU kernels
    # (fused_mapping.py; needs them built and a CPU float32 map), "reference" = the torch path
    # (render.py + losses.py), "auto" = fused where it applies, else the reference.
    kernels: Literal["auto", "fused", "reference"] = "auto"

    def validate(self, where: str = "mapping") -> None:
        _check_fields(self, where, {
            "iterations": NON_NEGATIVE, "first_frame_iterations": NON_NEGATIVE, "rays": Bound(1, 1 << 22),
            "keyframe_every": COUNT, "rays_per_keyframe": Bound(1, 1 << 22), "pose_lr": NON_NEGATIVE,
            "mesh_voxel_size": Bound(0.001, open_lo=False), "map_half_extent": POSITIVE})


@dataclass
class TrackingConfig(Validated):
    """Per-frame pose estimation against the frozen map.

    ``method``: "render" is the paper's (Sec. Tracking): Adam on the rendering loss of
    ``rays`` sampled rays for ``iterations`` steps. "sdf" aligns ``sdf_points`` back-projected
    depth pixels to the map's zero level set by Levenberg-Marquardt on their signed distances
    (``sdf_iterations`` steps, Huber weights). "sdf+render" follows the SDF stage by
    ``refine_iterations`` steps of the paper's method.
    """

    method: Literal["render", "sdf", "sdf+render"] = "sdf"
    iterations: int = 40  # "render": Adam steps
    rays: int = 1024  # M_t
    lr: float = 1e-3
    delta_max: float = 0.02  # metres, start of the sine schedule
    delta_min: float = 0.005  # metres, end of the sine schedule
    confidence_sampling: bool = True  # False: uniform pixel sampling (ablation)
    progressive_delta: bool = True  # False: fixed delta (ablation)
    # "sdf": depth pixels aligned to the surface per frame; four times as many gain little on
    # Kinect depth for four times the time (benchmarks/bench_tracking.py).
    sdf_points: int = 2048
    sdf_iterations: int = 8  # "sdf": Levenberg-Marquardt steps (one SDF forward + backward each)
    sdf_huber: float = 0.01  # metres: Huber threshold on the point-to-surface distance
    # "sdf" modes: after those steps, final_iterations more on a fresh, denser draw of
    # final_points points: near the optimum one Gauss-Newton step on more points averages depth
    # quantisation at a fraction of the cost of aligning them all from the start. It pays on
    # clean depth, not on Kinect noise, so it is off here and on in configs/replica.yaml.
    final_points: int = 8192
    final_iterations: int = 0
    refine_iterations: int = 5  # "sdf+render": rendering-based Adam steps after the SDF stage
    # SDF modes: weight of point-to-plane residuals against the last well-tracked frame's depth
    # (projective association, pairs within icp_max_distance metres) relative to the SDF
    # residuals; 0 = off (the map alone, as the paper): it gave no consistent gain.
    icp_weight: float = 0.0
    icp_max_distance: float = 0.05
    # Re-localisation when a frame cannot be tracked from the prediction nor the last good pose,
    # or its residual is relocalise_factor x that of the recent good frames (a jump, a gap in the
    # input): the ORB + PnP pose against the last well-tracked frame and, failing that, camera
    # positions on a grid of relocalise_step metres within relocalise_radius metres of the last
    # good one (scored by the SDF fit of a point subset, the relocalise_candidates best kept) are
    # refined by Levenberg-Marquardt. Radius 0 and no features = off.
    relocalise_radius: float = 0.3
    relocalise_step: float = 0.04
    relocalise_candidates: int = 4
    relocalise_factor: float = 3.0
    relocalise_features: bool = True  # first try ORB + PnP against the last well-tracked frame
    # SDF modes: weight of the photometric residuals (intensity 0..1, Huber photometric_huber)
    # of up to photometric_points textured pixels (gradient >= photometric_min_gradient per
    # pixel after a Gaussian blur of photometric_blur pixels) against the last well-tracked
    # frame's image, relative to the SDF residuals (metres, weighted 1/depth^2), on the frames
    # whose depth terms are degenerate (below); 0 = off.
    photometric_weight: float = 0.05
    photometric_points: int = 1024
    photometric_huber: float = 0.03
    photometric_blur: float = 1.0
    photometric_min_gradient: float = 0.004
    # pyramid levels of the photometric term (1 = full resolution only), each half the size of
    # the one before; photometric_level_iterations Levenberg-Marquardt steps on each coarser
    # level, coarsest first, bring a motion of several pixels into the full resolution's
    # basin (those steps model the depth terms by the last frame's normal equations: no SDF
    # evaluation) before the sdf_iterations at full resolution.
    photometric_levels: int = 4
    photometric_level_iterations: int = 2
    # SDF modes: a frame's depth terms (SDF, point-to-plane) are anisotropic when they pin some
    # translation or rotation less than degenerate_spread times the best-pinned one
    # (degeneracy.Constraint.spread: a wall, a wall above the floor, a corridor). Only such
    # frames can be reported degenerate: a direction of the final normal equations is weak
    # (TrackResult.degenerate) when its marginal information per depth point (camera-centred
    # translation or rotation, the SDF term's units: a point at 1 m depth facing it adds 1;
    # see degeneracy.py) is below degenerate_information. Frames whose depth terms alone are
    # degenerate so (TrackResult.geometry_degenerate, at the last frame's pose) use the
    # photometric term; elsewhere the map alone tracks, which drifts less than chaining images
    # and does not suffer colour that is not registered to depth or taken at another time
    # (1 = every frame).
    degenerate_spread: float = 0.1
    degenerate_information: float = 0.01
    # torch threads while a frame is tracked (0: the process's ``threads``). The SDF fit's ops
    # on 2048 points are too small for a second thread: waking it (passive OpenMP waits, see
    # nis_slam_core/__init__.py) costs more than it saves. The rendering modes' larger
    # batches may gain from 0.
    threads: int = 1

    def validate(self, where: str = "tracking") -> None:
        _check_fields(self, where, {
            "iterations": NON_NEGATIVE, "rays": Bound(1, 1 << 22), "lr": POSITIVE, "delta_max": POSITIVE,
            "delta_min": POSITIVE, "sdf_points": Bound(1, 1 << 22), "sdf_iterations": NON_NEGATIVE,
            "sdf_huber": POSITIVE, "final_points": Bound(1, 1 << 22), "final_iterations": NON_NEGATIVE,
            "refine_iterations": NON_NEGATIVE, "icp_weight": NON_NEGATIVE, "icp_max_distance": POSITIVE,
            "relocalise_radius": NON_NEGATIVE, "relocalise_step": POSITIVE, "relocalise_candidates": COUNT,
            "relocalise_factor": POSITIVE, "threads": Bound(0, 1024), "photometric_levels": Bound(1, 8),
            "photometric_level_iterations": NON_NEGATIVE, "degenerate_spread": Bound(0, 1)})
        if self.delta_min > self.delta_max:
            raise ConfigError(f"{where}.delta_min ({self.delta_min}) must be <= delta_max ({self.delta_max})")


@dataclass
class SemanticConfig(Validated):
    """Semantic field and multi-view fusion (paper Sec. Multi-view Noisy Semantic Fusion)."""

    n_classes: int = 10
    fusion: bool = True  # False: no multi-view fusion (ablation)
    fusion_frames: int = 4  # k previous non-keyframes warped into each keyframe
    fusion_weights: Literal["confidence", "uniform"] = "confidence"  # softmax(Conf) per view (paper), or equal (ablation)
    downsample: int = 4  # semantic maps are kept at 1/downsample of the image resolution

    def validate(self, where: str = "semantic") -> None:
        _check_fields(self, where, {"n_classes": Bound(1, MAX_CLASSES), "fusion_frames": NON_NEGATIVE,
                                    "downsample": Bound(1, 64)})


@dataclass
class LiveConfig(Validated):
    """The ``live`` schedule (``SlamConfig.schedule``): tracking never waits for mapping.

    Keyframes are chosen by need (motion since the last keyframe, time) and only while the
    mapper can absorb them (at most ``max_pending_keyframes`` sent and not yet in a received
    map). The mapper integrates the newest keyframes, then optimises in chunks of
    ``iterations_per_version`` iterations, publishing a map version after each, and rests
    after ``idle_iterations`` without a new keyframe.
    """

    keyframe_translation: float = 0.08  # metres of camera motion since the last keyframe
    keyframe_rotation: float = 0.15  # radians of camera rotation since the last keyframe
    keyframe_interval: float = 2.0  # seconds: a keyframe at least this often while tracking
    min_keyframe_interval: float = 0.25  # seconds between keyframes, whatever the motion
    max_pending_keyframes: int = 1  # keyframes sent that no received map holds yet
    # keyframes wanted while mapping was busy, kept spread along the path (the most redundant
    # dropped), sent when mapping has room and none is wanted, the rest when the input ends
    max_deferred_keyframes: int = 16
    input_end: float = 1.0  # seconds without a frame: the input ended, deferred keyframes are mapped
    fusion_stride: int = 4  # every n-th tracked non-keyframe is a fusion view (segmented)
    # The first map: enough iterations that tracking against it is accurate to a few mm (30
    # leave it ~1 cm off), few enough that it comes within seconds; the chunks that follow
    # continue its fit.
    first_map_iterations: int = 50
    iterations_per_version: int = 10
    idle_iterations: int = 300  # iterations after the newest keyframe before mapping rests
    finish_iterations: int = 100  # iterations after the input ends, before the map is saved
    semantic_wait: float = 1.5  # seconds a keyframe waits for its segmentation before it maps without
    odometry_points: int = 4096  # frame-to-frame point-to-plane pairs while no map is usable
    odometry_iterations: int = 8
    # 1/metres: range sigma of the bilateral filter over the odometry reference's inverse depth
    # (where its plane normals come from); 0 = none
    odometry_smoothing: float = 0.005
    # metres: a map-tracked pose further than this from the frame-to-frame estimate is not
    # trusted, the odometry pose is taken; 0 = off (the default: the odometry's reference
    # drifts, so once it has overruled the map it would keep doing so)
    map_check: float = 0.0
    # the map tracks a frame only where at least this fraction of the frame's points lie in the
    # view of keyframes it holds; elsewhere frames go frame to frame until the map has grown;
    # 0 = always
    map_coverage: float = 0.9
    # seconds a frame may wait for tracking (see nis_slam_core.frame_queue): a slow step is
    # caught up instead of skipping a frame; older frames are skipped; 0 = the newest only
    max_frame_age: float = 0.1

    def validate(self, where: str = "live") -> None:
        _check_fields(self, where, {
            "keyframe_translation": NON_NEGATIVE, "keyframe_rotation": NON_NEGATIVE, "keyframe_interval": POSITIVE,
            "min_keyframe_interval": NON_NEGATIVE, "max_pending_keyframes": COUNT, "max_deferred_keyframes": COUNT,
            "input_end": POSITIVE, "fusion_stride": COUNT, "first_map_iterations": COUNT,
            "iterations_per_version": COUNT, "idle_iterations": NON_NEGATIVE, "finish_iterations": NON_NEGATIVE,
            "semantic_wait": NON_NEGATIVE, "odometry_points": Bound(16), "odometry_iterations": COUNT,
            "odometry_smoothing": NON_NEGATIVE,
            "map_check": NON_NEGATIVE, "map_coverage": Bound(0, 1), "max_frame_age": NON_NEGATIVE})


@dataclass
class SlamConfig(Validated):
    """Everything NIS-SLAM needs, in one place.

    ``schedule``: "exact" = tracking never runs ahead of the map that holds its last keyframe
    and every ``mapping.keyframe_every``-th frame is a keyframe (the accuracy reference, any
    input rate); "live" = tracking never waits for mapping (see :class:`LiveConfig`).
    """

    device: str = "cpu"
    threads: int = 2
    seed: int = 0
    schedule: Literal["exact", "live"] = "exact"
    encoding: EncodingConfig = field(default_factory=EncodingConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    live: LiveConfig = field(default_factory=LiveConfig)

    def validate(self, where: str = "") -> None:
        _check_fields(self, where, {"threads": Bound(1, 1024), "seed": NON_NEGATIVE})
        if not re.fullmatch(r"cpu|cuda(:\d+)?", self.device):
            raise ConfigError(f"device: expected cpu, cuda or cuda:N, got {self.device!r}")
        for f in dataclasses.fields(self):
            section = getattr(self, f.name)
            if isinstance(section, Validated):
                section.validate(f.name)


FLOAT_TEXT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")  # a decimal number, as YAML 1.2 reads one


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    """Check ``value`` against a field annotation, converting ints to floats where allowed."""
    origin = typing.get_origin(annotation)
    if origin is Literal:
        if value not in typing.get_args(annotation):
            raise ConfigError(f"{where}: {value!r} is not one of {typing.get_args(annotation)}")
        return value
    if annotation is float:
        if isinstance(value, str) and FLOAT_TEXT.fullmatch(value.strip()):
            return float(value)  # YAML 1.1 (PyYAML) reads 1e-6, without a dot, as a string
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if annotation in (int, bool, str):
        if not isinstance(value, annotation) or (annotation is int and isinstance(value, bool)):
            raise ConfigError(f"{where}: expected {annotation.__name__}, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported annotation {annotation!r}")


def _apply(obj: Any, data: dict[str, Any], where: str) -> None:
    """Recursively write a mapping onto a dataclass instance, rejecting unknown keys."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in data.items():
        path = f"{where}.{key}" if where else key
        if key not in names:
            raise ConfigError(f"unknown config key {path!r}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            _apply(current, value, path)
        else:
            setattr(obj, key, _coerce(value, hints[key], path))


def config_from_dict(data: dict[str, Any], base: SlamConfig | None = None) -> SlamConfig:
    """Build a config from nested plain data (as read from YAML) over ``base`` or defaults."""
    cfg = copy.deepcopy(base) if base is not None else SlamConfig()
    _apply(cfg, data or {}, "")
    cfg.validate()
    return cfg


def load_config(path: str | Path, base: SlamConfig | None = None) -> SlamConfig:
    """Read a YAML config file (safe loader) over ``base`` or the defaults."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    try:
        return config_from_dict(data or {}, base)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def config_to_dict(cfg: SlamConfig) -> dict[str, Any]:
    """Plain nested data for YAML output."""
    return dataclasses.asdict(cfg)


def save_config(cfg: SlamConfig, path: str | Path) -> None:
    """Write the config as YAML (loadable by :func:`load_config`)."""
    from .fileio import atomic_write_text

    atomic_write_text(path, yaml.safe_dump(config_to_dict(cfg), sort_keys=False))


def apply_overrides(cfg: SlamConfig, items: list[str]) -> SlamConfig:
    """``cfg`` with "section.key=value" or top-level "key=value" overrides applied (values
    parsed as YAML), e.g. from a benchmark's ``--set mapping.iterations=20`` or ``--set
    seed=1``; returns a new config. A malformed item is a ConfigError."""
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not (sep and section and (name or not dot)):
            raise ConfigError(f"override {item!r}: expected SECTION.KEY=VALUE or KEY=VALUE")
        data = {section: {name: yaml.safe_load(value)}} if dot else {section: yaml.safe_load(value)}
        cfg = config_from_dict(data, cfg)
    return cfg
