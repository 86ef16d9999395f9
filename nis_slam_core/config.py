"""The one typed configuration of NIS-SLAM: dataclasses, loaded from and saved to YAML.

The CLI, the ROS nodes and the tests all build a :class:`SlamConfig`. Defaults are the paper's
(Implementation Details); ``configs/*.yaml`` hold the per-dataset overrides. Unknown keys and
wrongly typed values are errors, never silently ignored.
"""

from __future__ import annotations

import copy
import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml


class ConfigError(ValueError):
    """A configuration file or override does not match the schema."""


@dataclass
class EncodingConfig:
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


@dataclass
class ModelConfig:
    """Decoder sizes (paper: 2 FC layers, 32 wide; SDF + 15-d latent)."""

    hidden_dim: int = 32
    latent_dim: int = 15
    truncation: float = 0.05  # metres; the SDF output is in units of this distance
    seed: int = 0


@dataclass
class RenderConfig:
    """SDF volume rendering (paper Sec. SDF-based Volume Rendering)."""

    n_uniform: int = 32  # M_c samples between near and far
    n_surface: int = 11  # M_f samples around the measured depth
    # metres: half-width of the near-surface sample interval (the paper gives none). Samples
    # out to one truncation (0.05) reach where single-ray targets overstate the distance most
    # (another surface near the ray, oblique incidence) and leave the zero level behind
    # observed surfaces; half of them within +- surface_inner_range keeps the band covered
    # and the level in place. Mean SDF at observed points of tests/core/test_sdf_bias.py's box:
    # +2.6 mm (0.05 alone), +0.5 mm (0.02 alone), +1.0 mm (0.05 with inner 0.015; BA drift
    # 0.9 vs 1.4 mm). ATE cm (bench_tracking.py, small budget; 0.05 alone -> 0.02 alone ->
    # 0.05 with inner 0.015): synthetic room 0.29 -> 0.40 -> 0.20, TUM fr2/desk (3 seeds)
    # 0.94 -> 0.84 -> 0.87, ICL-NUIM 0.15 -> 0.31 -> 0.17.
    surface_range: float = 0.05
    surface_inner_range: float = 0.015  # metres; > 0: half of the M_f samples from +- this (sample_depths)
    near: float = 0.1  # metres
    far: float = 5.0  # metres; also the largest depth used
    delta: float = 0.005  # metres: width of the Gaussian bell weight exp(-sdf^2 / delta^2)


@dataclass
class LossConfig:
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
    # near the ray), which leaves the zero level slightly behind observed surfaces: +2.6 vs
    # +1.2 mm mean SDF at observed points in tests/core/test_sdf_bias.py's box (+0.5 vs
    # +0.1 mm with render.surface_range 0.02), 22% less mean |SDF| on a synthetic room
    # (benchmarks/bench_sdf_bias.py). It did not turn into better tracking or meshes there
    # (surface_range 0.05, pose_lr 1e-4: ATE 0.28 vs 0.33 cm synthetic, 0.92 vs 0.96 cm TUM
    # fr2/desk; mesh accuracy 1.09 vs 1.11 cm), so the paper's stays the default.
    sdf_distance: Literal["projective", "normal"] = "projective"
    sdf_min_scale: float = 0.2  # "normal": lower clamp of k (grazing rays, noisy normals)


@dataclass
class OptimConfig:
    """Adam settings (paper: lr 0.01, betas (0.9, 0.999), eps 1e-15)."""

    lr: float = 0.01
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-15


@dataclass
class MappingConfig:
    """Keyframe bundle adjustment (paper Sec. Mapping)."""

    iterations: int = 100  # per mapping step (Replica 100, ScanNet 50)
    first_frame_iterations: int = 500
    rays: int = 2048  # M_m rays per iteration, drawn from the keyframe ray database
    keyframe_every: int = 5  # k: a keyframe and a BA step every k frames
    rays_per_keyframe: int = 2048  # ray subset stored per keyframe (Co-SLAM style)
    optimize_poses: bool = True
    # Adam learning rate of the keyframe pose corrections (the paper gives none). Each mapping
    # step starts a fresh pose optimiser, whose first steps move every pose by about this much
    # per iteration whatever the gradient; at 1e-3 (rad, m) BA walked GT keyframe poses of the
    # synthetic room 7 mm / 0.3 deg off in 30 steps (benchmarks/bench_sdf_bias.py
    # --optimize-poses), a misregistered map whose SDF at observed points grows with depth.
    pose_lr: float = 1e-4
    mesh_voxel_size: float = 0.02  # metres: marching-cubes grid spacing of the output meshes
    map_half_extent: float = 6.0  # metres: map box = first camera position +- this (if no bounds given)


@dataclass
class TrackingConfig:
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
    # "sdf": depth pixels aligned to the surface per frame. 8192 gains little on Kinect depth
    # for 4x the time. ATE cm 2048 -> 8192 (bench_tracking.py --set threads=1, small mapping
    # budget, distorted TUM images): TUM fr2/desk 0.85 -> 0.82, fr1/desk 0.28 -> 0.26,
    # 7-Scenes 0.79 -> 0.72 (Open3D 0.86 / 0.31 / 4.17); 27-33 -> 113-139 ms per frame.
    sdf_points: int = 2048
    sdf_iterations: int = 8  # "sdf": Levenberg-Marquardt steps (one SDF forward + backward each)
    sdf_huber: float = 0.01  # metres: Huber threshold on the point-to-surface distance
    # "sdf" modes: after those steps, final_iterations more on a fresh, denser draw of
    # final_points points: near the optimum one Gauss-Newton step on more points averages depth
    # quantisation at a fraction of the cost of aligning them all from the start. It pays on
    # clean depth, not on Kinect noise, so it is off here and on in configs/replica.yaml. ATE cm
    # / ms per frame off -> 4096 -> 8192 (bench_tracking.py --set threads=1, one loaded core):
    # ICL-NUIM 0.033 / 17.5 -> 0.023 / 30.6 -> 0.013 / 50.9 (Open3D 0.030); TUM fr2/desk 0.75 /
    # 41.7 -> 0.77 / 50.6 -> 0.72 / 58.8 (Open3D 0.83); fr1/desk 0.25 -> 0.30 (4096) -> 0.27.
    final_points: int = 8192
    final_iterations: int = 0
    refine_iterations: int = 5  # "sdf+render": rendering-based Adam steps after the SDF stage
    # SDF modes: weight of point-to-plane residuals against the last well-tracked frame's depth
    # (projective association, pairs within icp_max_distance metres) relative to the SDF
    # residuals; 0 = off (the map alone, as the paper). ATE cm at 0 -> 1 (bench_tracking.py,
    # small budget, 2048 points, one run each): TUM fr2/desk 0.91 -> 0.96, fr1/desk 0.35 ->
    # 0.29, 7-Scenes 0.71 -> 0.72, ICL-NUIM 0.17 -> 0.11: no consistent gain, so off.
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
    # frame's image, relative to the SDF residuals (metres, weighted 1/depth^2); 0 = off.
    # Off by default: at 0.05 (bench_tracking.py, small mapping budget, loaded 2-core box) the
    # tuning seed's stress scenes gained (wall 54.8 -> 0.37 cm ATE over 120 frames, corridor
    # 0.24, untextured corridor 9.2 -> 8.0 over 30) but the held-out seed lost: wall 19.4 ->
    # 56.0 cm, wall above floor 20.3 -> 21.3, furnished room 0.22 -> 0.36 (60-90 frames):
    # the first tracked frame has no reference, and the map's bias along the wall then wins.
    photometric_weight: float = 0.0
    photometric_points: int = 2048
    photometric_huber: float = 0.03
    photometric_blur: float = 1.0
    photometric_min_gradient: float = 0.004
    # SDF modes: a direction of the final normal equations is weak (TrackResult.degenerate)
    # when its marginal information per depth point (camera-centred translation or rotation,
    # the SDF term's units: a point at 1 m depth facing it adds 1; see degeneracy.py) is
    # below this. Translation, per point, median over 30-frame runs (synthetic config, small
    # mapping budget), depth terms alone -> with photometric_weight 0.05: one wall 0.001 ->
    # 0.017, wall above floor 0.002 -> 0.09, corridor 0.008 -> 0.039, untextured corridor
    # 0.008 -> 0.008, furnished room 0.005 -> 0.023. Depth alone cannot tell a corridor from
    # a room (its map edge at the depth limit pins the walk a little), so 0.003 flags the
    # wall views only; with the photometric term on, 0.012 also flags the untextured corridor.
    degenerate_information: float = 0.003
    # torch threads while a frame is tracked (0: the process's ``threads``). The SDF fit's ops
    # on 2048 points are too small for a second thread: waking it (passive OpenMP waits, see
    # nis_slam_core/__init__.py) costs more than it saves. bench_tracking.py --modes sdf (code
    # at 54ab0e1, mapping on two threads, two runs), tracking ms per frame on two threads ->
    # one: synthetic 40.0 -> 24.3, fr2/desk 71.8 -> 35.8, fr1/desk 88.8 -> 36.3, 7-Scenes
    # 67.4 -> 40.5, ICL-NUIM 69.9 -> 52.4. The rendering modes' larger batches may gain from 0.
    threads: int = 1


@dataclass
class SemanticConfig:
    """Semantic field and multi-view fusion (paper Sec. Multi-view Noisy Semantic Fusion)."""

    n_classes: int = 10
    fusion: bool = True  # False: no multi-view fusion (ablation)
    fusion_frames: int = 4  # k previous non-keyframes warped into each keyframe
    fusion_weights: Literal["confidence", "uniform"] = "confidence"  # softmax(Conf) per view (paper), or equal (ablation)
    downsample: int = 4  # semantic maps are kept at 1/downsample of the image resolution


@dataclass
class SlamConfig:
    """Everything NIS-SLAM needs, in one place."""

    device: str = "cpu"
    threads: int = 2
    seed: int = 0
    encoding: EncodingConfig = field(default_factory=EncodingConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    """Check ``value`` against a field annotation, converting ints to floats where allowed."""
    origin = typing.get_origin(annotation)
    if origin is Literal:
        if value not in typing.get_args(annotation):
            raise ConfigError(f"{where}: {value!r} is not one of {typing.get_args(annotation)}")
        return value
    if annotation is float:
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
    Path(path).write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))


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
