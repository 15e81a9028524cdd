"""Label store (SQLite), terrain transitions, hold masks, propagation, export."""
