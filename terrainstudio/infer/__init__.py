"""On-demand inference jobs and the model registry over models/."""
