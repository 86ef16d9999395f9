"""Semantic classes of the synthetic scenes (ids are the values in ``labels/*.png``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SemanticClass:
    id: int
    name: str
    color: tuple[int, int, int]  # RGB, for label visualisation


CLASSES: tuple[SemanticClass, ...] = (
    SemanticClass(0, "wall", (174, 199, 232)),
    SemanticClass(1, "floor", (152, 223, 138)),
    SemanticClass(2, "ceiling", (120, 110, 200)),
    SemanticClass(3, "table", (255, 152, 150)),
    SemanticClass(4, "chair", (188, 189, 34)),
    SemanticClass(5, "sofa", (140, 86, 75)),
    SemanticClass(6, "cabinet", (31, 119, 180)),
    SemanticClass(7, "box", (255, 187, 120)),
    SemanticClass(8, "lamp", (247, 182, 210)),
    SemanticClass(9, "picture", (148, 103, 189)),
    SemanticClass(10, "door", (214, 39, 40)),
)
"""Class table: wall, floor, ceiling, table, chair, sofa, cabinet (also shelves), box (boxes,
books, small objects), lamp, picture, door."""

CLASS_IDS: dict[str, int] = {c.name: c.id for c in CLASSES}
