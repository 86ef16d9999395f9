"""Label map: the SLAM's class names and colours, and an optional model->SLAM class mapping.

File format (YAML, read with the safe loader)::

    classes:                  # the SLAM's classes; class id = position in this list
      - name: floor
        color: [128, 64, 128]   # RGB 0..255; optional (a fixed palette fills it in)
      - name: wall
    model_classes:            # optional: the model's output classes, in output order,
      - name: carpet          # each naming the SLAM class it counts as
        slam_class: floor
      - name: tiles
        slam_class: floor

Without ``model_classes`` the model's classes are the SLAM's classes, one to one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .errors import LabelMapError


def default_palette(n: int) -> np.ndarray:
    """``n`` distinct RGB colours, [n, 3] uint8 (the PASCAL VOC bit-interleaving palette)."""
    out = np.zeros((n, 3), dtype=np.uint8)
    for i in range(n):
        c, r, g, b = i, 0, 0, 0
        for j in range(8):
            r |= ((c >> 0) & 1) << (7 - j)
            g |= ((c >> 1) & 1) << (7 - j)
            b |= ((c >> 2) & 1) << (7 - j)
            c >>= 3
        out[i] = (r, g, b)
    return out


@dataclass(frozen=True)
class LabelMap:
    """Class names and colours of the SLAM, and how the model's classes map onto them.

    ``names``: SLAM class names (class id = index). ``colors``: [C, 3] uint8 RGB.
    ``model_names``/``model_to_slam``: the model's class names and, per model class, its SLAM
    class id ([C_model] int64); both None when the model's classes are the SLAM's.
    """

    names: tuple[str, ...]
    colors: np.ndarray
    model_names: tuple[str, ...] | None = None
    model_to_slam: np.ndarray | None = None

    @property
    def n_classes(self) -> int:
        """Number of SLAM classes."""
        return len(self.names)

    @property
    def n_model_classes(self) -> int:
        """Number of classes the model must output."""
        return len(self.model_names) if self.model_names is not None else len(self.names)

    def mapping_matrix(self) -> np.ndarray | None:
        """[C_model, C] float32 0/1 matrix summing model-class probabilities into SLAM classes."""
        if self.model_to_slam is None:
            return None
        m = np.zeros((self.n_model_classes, self.n_classes), dtype=np.float32)
        m[np.arange(self.n_model_classes), self.model_to_slam] = 1.0
        return m

    def colorize(self, labels: np.ndarray) -> np.ndarray:
        """[H, W] class ids -> [H, W, 3] uint8 RGB (ids out of range are black)."""
        lut = np.zeros((max(self.n_classes, int(labels.max(initial=0)) + 1), 3), np.uint8)
        lut[: self.n_classes] = self.colors
        return lut[labels]

    def to_dict(self) -> dict[str, Any]:
        """Plain data in the file format (for :func:`save_label_map`)."""
        data: dict[str, Any] = {
            "classes": [
                {"name": n, "color": [int(v) for v in c]} for n, c in zip(self.names, self.colors)
            ]
        }
        if self.model_names is not None and self.model_to_slam is not None:
            data["model_classes"] = [
                {"name": n, "slam_class": self.names[int(s)]}
                for n, s in zip(self.model_names, self.model_to_slam)
            ]
        return data


def label_map_from_names(names: list[str] | tuple[str, ...]) -> LabelMap:
    """A one-to-one label map with the default palette."""
    return LabelMap(tuple(str(n) for n in names), default_palette(len(names)))


def _parse_color(value: Any, where: str) -> tuple[int, int, int]:
    ok = (
        isinstance(value, (list, tuple))
        and len(value) == 3
        and all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 255 for v in value)
    )
    if not ok:
        raise LabelMapError(f"{where}: color must be three integers 0..255, got {value!r}")
    return (value[0], value[1], value[2])


def label_map_from_dict(data: Any, where: str = "label map") -> LabelMap:
    """Validate plain data (as read from YAML) and build a :class:`LabelMap`."""
    if not isinstance(data, dict):
        raise LabelMapError(f"{where}: expected a mapping with 'classes', got {type(data).__name__}")
    unknown = set(data) - {"classes", "model_classes"}
    if unknown:
        raise LabelMapError(f"{where}: unknown keys {sorted(unknown)}")
    classes = data.get("classes")
    if not isinstance(classes, list) or not classes:
        raise LabelMapError(f"{where}: 'classes' must be a non-empty list")
    names: list[str] = []
    colors: list[tuple[int, int, int] | None] = []
    for i, entry in enumerate(classes):
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
            raise LabelMapError(f"{where}: classes[{i}] needs a string 'name', got {entry!r}")
        extra = set(entry) - {"name", "color"}
        if extra:
            raise LabelMapError(f"{where}: classes[{i}] has unknown keys {sorted(extra)}")
        names.append(entry["name"])
        colors.append(_parse_color(entry["color"], f"{where}: classes[{i}]") if "color" in entry else None)
    if len(set(names)) != len(names):
        raise LabelMapError(f"{where}: class names are not unique: {names}")
    palette = default_palette(len(names))
    color_arr = np.array([c if c is not None else palette[i] for i, c in enumerate(colors)], np.uint8)

    model_names = model_to_slam = None
    if data.get("model_classes") is not None:
        entries = data["model_classes"]
        if not isinstance(entries, list) or not entries:
            raise LabelMapError(f"{where}: 'model_classes' must be a non-empty list")
        index = {n: i for i, n in enumerate(names)}
        mn: list[str] = []
        ms: list[int] = []
        for i, entry in enumerate(entries):
            if (
                not isinstance(entry, dict)
                or set(entry) != {"name", "slam_class"}
                or not isinstance(entry["name"], str)
            ):
                raise LabelMapError(
                    f"{where}: model_classes[{i}] must be {{name: str, slam_class: str}}, got {entry!r}"
                )
            if entry["slam_class"] not in index:
                raise LabelMapError(
                    f"{where}: model_classes[{i}] ({entry['name']!r}) maps to unknown SLAM class "
                    f"{entry['slam_class']!r}; SLAM classes are {names}"
                )
            mn.append(entry["name"])
            ms.append(index[entry["slam_class"]])
        model_names, model_to_slam = tuple(mn), np.array(ms, dtype=np.int64)
    return LabelMap(tuple(names), color_arr, model_names, model_to_slam)


def load_label_map(path: str | Path) -> LabelMap:
    """Read a label map YAML file; raises :class:`LabelMapError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise LabelMapError(f"label map file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise LabelMapError(f"{path}: not valid YAML: {exc}") from exc
    return label_map_from_dict(data, str(path))


def save_label_map(label_map: LabelMap, path: str | Path) -> None:
    """Write a label map YAML file loadable by :func:`load_label_map`."""
    Path(path).write_text(yaml.safe_dump(label_map.to_dict(), sort_keys=False))
