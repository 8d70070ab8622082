"""The terrain class table shared by the simulator, the classifier and the map bundle.

The integer codes are stored in rasters and files; never renumber, only append.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class TerrainClass:
    code: int
    name: str
    #: display colour, RGB 0..255
    colour: tuple[int, int, int]


TERRAIN_CLASSES: tuple[TerrainClass, ...] = (
    TerrainClass(0, "unknown", (128, 128, 128)),
    TerrainClass(1, "floor", (205, 190, 160)),
    TerrainClass(2, "pavement", (170, 170, 165)),
    TerrainClass(3, "road", (80, 80, 85)),
    TerrainClass(4, "grass", (90, 160, 70)),
    TerrainClass(5, "gravel", (160, 145, 120)),
    TerrainClass(6, "sand", (225, 205, 140)),
    TerrainClass(7, "water", (60, 110, 200)),
    TerrainClass(8, "steep", (140, 90, 60)),
    TerrainClass(9, "stairs", (175, 120, 150)),
    TerrainClass(10, "building", (120, 60, 60)),
    TerrainClass(11, "obstacle", (30, 30, 30)),
)

CLASS_BY_NAME: dict[str, TerrainClass] = {c.name: c for c in TERRAIN_CLASSES}
CLASS_BY_CODE: dict[int, TerrainClass] = {c.code: c for c in TERRAIN_CLASSES}


def class_code(name: str) -> int:
    try:
        return CLASS_BY_NAME[name].code
    except KeyError:
        known = ", ".join(CLASS_BY_NAME)
        raise KeyError(f"unknown terrain class {name!r} (known: {known})") from None


def class_table() -> list[dict[str, object]]:
    """The table as JSON-ready rows (for manifests and run files)."""
    return [{"code": c.code, "name": c.name, "colour": list(c.colour)} for c in TERRAIN_CLASSES]


#: classes of discrete objects (landmarks); codes stored in files, append only
OBJECT_CLASSES: tuple[str, ...] = (
    "unknown",
    "wall",
    "tree",
    "pillar",
    "post",
    "pole",
    "corner",
    "bench",
    "building",
    "visual",
)


def object_code(name: str) -> int:
    try:
        return OBJECT_CLASSES.index(name)
    except ValueError:
        raise KeyError(
            f"unknown object class {name!r} (known: {', '.join(OBJECT_CLASSES)})"
        ) from None
