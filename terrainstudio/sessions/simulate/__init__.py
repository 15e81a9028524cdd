"""TerrainStudio sessions/simulate."""
