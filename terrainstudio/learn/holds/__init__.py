"""Doc 004 hold prediction (docs/HOLDS.md "Hold models"): the tilt-aware CNN of sec. III-B and its
Table II baselines (no angle, I only, D only, the linear SVM on the 22 hand-crafted features of
sec. III-E), their dataset, training, evaluation, whole-image prediction and the sec. IV route
planner."""
