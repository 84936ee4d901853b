"""Scene builders shared by the CLI, tests, benchmarks and notebooks."""

from ._fill import FillSpec as FillSpec, fill as fill, fill_scene as fill_scene, place_above as place_above

__all__ = ["FillSpec", "fill_scene", "fill", "place_above"]
