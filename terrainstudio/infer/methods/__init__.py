"""Built-in inference methods (the physics baselines of doc 000)."""
