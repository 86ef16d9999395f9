"""The typed config: defaults are the paper's, YAML round-trips, bad keys/values are errors."""

import pytest

from nis_slam_core.config import ConfigError, SlamConfig, config_from_dict, load_config, save_config


def test_paper_defaults():
    cfg = SlamConfig()
    # free space / SDF swapped w.r.t. the paper's text (see LossConfig): Co-SLAM's setting
    assert (cfg.loss.color, cfg.loss.depth, cfg.loss.free_space, cfg.loss.sdf) == (5.0, 0.1, 10.0, 1000.0)
    assert (cfg.loss.semantic, cfg.loss.smoothness) == (1.0, 1e-6)
    assert cfg.model.truncation == 0.05 and cfg.model.hidden_dim == 32 and cfg.model.latent_dim == 15
    assert cfg.encoding.n_levels == 16 and cfg.encoding.n_features == 2 and cfg.encoding.finest_scale == 0.02
    assert cfg.optim.lr == 0.01 and cfg.optim.eps == 1e-15
    assert cfg.tracking.iterations == 40 and cfg.mapping.iterations == 100


def test_yaml_round_trip(tmp_path):
    cfg = config_from_dict({"tracking": {"iterations": 7, "confidence_sampling": False}, "encoding": {"kind": "hashgrid"}})
    path = tmp_path / "c.yaml"
    save_config(cfg, path)
    again = load_config(path)
    assert again == cfg and again.tracking.iterations == 7 and again.encoding.kind == "hashgrid"


def test_override_does_not_mutate_base():
    base = SlamConfig()
    new = config_from_dict({"mapping": {"rays": 16}}, base)
    assert new.mapping.rays == 16 and base.mapping.rays == 2048


@pytest.mark.parametrize(
    "data, message",
    [
        ({"nope": 1}, "unknown config key 'nope'"),
        ({"tracking": {"iters": 1}}, "tracking.iters"),
        ({"tracking": {"iterations": "ten"}}, "expected int"),
        ({"tracking": {"iterations": True}}, "expected int"),
        ({"render": {"delta": "x"}}, "expected a number"),
        ({"encoding": {"kind": "cube"}}, "not one of"),
        ({"tracking": 3}, "expected a mapping"),
    ],
)
def test_bad_values_are_errors(data, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict(data)


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("tracking: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)


def test_apply_overrides():
    from nis_slam_core.config import ConfigError, SlamConfig, apply_overrides

    cfg = apply_overrides(SlamConfig(), ["mapping.iterations=20", "render.far=6.5", "seed=3"])
    assert (cfg.mapping.iterations, cfg.render.far, cfg.seed) == (20, 6.5, 3)
    for bad in ("mapping.iterations", "iterations=3", "mapping.nope=1", "mapping.=1", "=2"):
        with pytest.raises(ConfigError):
            apply_overrides(SlamConfig(), [bad])


def test_exponent_floats_read_as_numbers(tmp_path):
    """PyYAML (YAML 1.1) reads 1e9 and 1e-6, without a dot, as strings: float fields take them
    as numbers, from an override or a file; an int field and a word are still refused."""
    from nis_slam_core.config import apply_overrides

    cfg = apply_overrides(SlamConfig(), ["tracking.degenerate_information=1e9", "render.delta=5E-3"])
    assert (cfg.tracking.degenerate_information, cfg.render.delta) == (1e9, 5e-3)
    path = tmp_path / "exp.yaml"
    path.write_text("tracking:\n  photometric_weight: 1e-6\n")
    assert load_config(path).tracking.photometric_weight == 1e-6
    for bad in ("mapping.iterations=1e3", "render.delta=e3", "render.delta=fast"):
        with pytest.raises(ConfigError):
            apply_overrides(SlamConfig(), [bad])


@pytest.mark.parametrize(
    "data, message",
    [
        ({"tracking": {"iterations": -5}}, r"tracking\.iterations: must be >= 0, got -5"),
        ({"mapping": {"keyframe_every": 0}}, r"mapping\.keyframe_every: must be >= 1"),
        ({"mapping": {"rays": 0}}, r"mapping\.rays"),
        ({"semantic": {"n_classes": 100000000}}, r"semantic\.n_classes: must be <= 1024"),
        ({"encoding": {"log2_hashmap_size": 40}}, r"encoding\.log2_hashmap_size: must be <= 26"),
        ({"render": {"far": 0.05}}, r"render\.far .* must be > near"),
        ({"render": {"delta": 0}}, r"render\.delta: must be > 0"),
        ({"loss": {"sdf": float("nan")}}, r"loss\.sdf: must be a finite number"),
        ({"tracking": {"delta_min": 0.1}}, r"tracking\.delta_min .* must be <= delta_max"),
        ({"threads": 0}, r"threads: must be >= 1"),
        ({"device": "gpu"}, r"device: expected cpu"),
    ],
)
def test_out_of_range_values_are_errors(data, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict(data)


def test_range_checks_run_on_files_and_direct_construction(tmp_path):
    from nis_slam_core.config import TrackingConfig

    path = tmp_path / "bad.yaml"
    path.write_text("tracking:\n  iterations: -5\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: tracking\.iterations"):
        load_config(path)
    with pytest.raises(ConfigError, match=r"tracking\.sdf_points"):
        TrackingConfig(sdf_points=0)
