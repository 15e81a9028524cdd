"""On-demand inference: the method registry, background jobs, the derived/ result cache, metrics.

Methods now: the doc 000 physics baselines ``li`` (fill gaps) and ``pose`` (solve the pose on a
map); learned models register through :func:`terrainstudio.infer.registry.register_method`.
"""

from .registry import InferenceMethod, RunContext, get_method, list_methods, register_method

__all__ = ["InferenceMethod", "RunContext", "get_method", "list_methods", "register_method"]
