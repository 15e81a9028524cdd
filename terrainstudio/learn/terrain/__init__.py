"""Doc 001: terrain properties from images (issue 16).

* :mod:`.ground_reaction`: the ground reaction score (sec. II-B2): stance segmentation from the
  foot force signals, a generalized Morse wavelet CWT, PCA per leg and direction;
* :mod:`.networks`: the ERFNet-like encoder-decoder with skip connections (sec. II-C);
* :mod:`.dataset`, :mod:`.train`, :mod:`.evaluate`: training on propagated foothold labels
  (weak labels) with Mean Teacher, evaluation against the simulator's true class images;
* :mod:`.costmap`: the cost grid of sec. III-E (per-cell Kalman update) and Dijkstra planning.
"""
