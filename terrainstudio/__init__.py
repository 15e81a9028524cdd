"""TerrainStudio: replay, label, infer and inspect recorded robot-terrain interaction runs."""

__version__ = "0.1.0"
