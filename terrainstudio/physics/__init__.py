"""First-principle pose solver, KKT-loss, contact / collision queries (doc 000).

* :func:`solve_pose` — rest B robots on a terrain at once (eq. 1, 5; projected Gauss-Newton +
  Armijo on the exterior-penalty merit, correspondences re-established every iteration).
* :func:`kkt_loss` — distance of a heightmap from making a pose a constrained optimum (eq. 3, 4,
  Alg. 1), batched exact NNLS through its 3-unknown dual, differentiable w.r.t. the heights.
* :func:`collision_query` — signed clearance of every robot point above the terrain.
"""

from .collision import collision_query
from .kkt import KKTResult, kkt_loss, nnls_dual
from .pose import GRAVITY, PoseSolution, solve_pose

__all__ = ["solve_pose", "PoseSolution", "kkt_loss", "KKTResult", "collision_query", "nnls_dual", "GRAVITY"]
