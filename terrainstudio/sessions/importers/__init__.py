"""TerrainStudio sessions/importers."""
