"""Robot mass-point models (YAML descriptions shipped as package data)."""
