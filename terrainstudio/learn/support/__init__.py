"""Doc 000 learned support terrain: samples (dataset), networks, losses, training (and evaluation).

Modules import torch; nothing here is imported by ``terrainstudio --help``.
"""
