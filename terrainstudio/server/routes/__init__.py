"""TerrainStudio server/routes."""
