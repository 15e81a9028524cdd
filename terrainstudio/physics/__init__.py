"""First-principle pose solver, KKT-loss, contact / collision queries (doc 000)."""
