"""viser scene builders and rerun logging."""
