"""Dense LU of the *reduced* Jacobian — never of the full (n+m)² one.

* C_r = 0: the gap is eliminated exactly, J = A + c D + λ B K_{:,f} (n × n),
  ``CoupledProblem.jacobian``.
* C_r > 0: with the Jacobian blocks
      [ A          B     ] [v1]   [r1]      A = ∂r_P/∂P (+ pore map), B = ∂r_P/∂H,
      [ −λ K E     I − K d ] [v2] = [r2]      d = dP_r/dH (diagonal), E: free → all
  the load perturbation u = λ E v1 + d v2 satisfies v2 = r2 + K u and
      (A S_f + λ B K) u = λ (r1 − B r2) + A (d r2)_f   on free rows,
      S_b u = (d r2)_b                                 on boundary rows,
  with S = I − d K; then v1 = (S u − d r2)_f / λ. That is one m × m dense
  system instead of (n + m)² — eight times fewer flops for the LU.

Entries below 1e-20 of the largest are flushed before factorising (denormals
slow it three-fold). The factorisation is single precision by default (half
the time; GMRES restores full accuracy), double as the coarse solve of
``multilevel.TwoLevel`` (single would cap GMRES at ~1e-6).
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from ...model import repulsion
from .protocol import Preconditioner


class ReducedLU(Preconditioner):
    """LU of the reduced Jacobian at some iterate, applied as J⁻¹ (see module doc)."""

    name = "dense_lu"

    def __init__(self, dtype=np.float32):
        super().__init__()
        self.dtype = dtype
        self._lu = None

    def _build(self, problem, z) -> int:
        s = problem.state
        self._repulsive = s.repulsive
        if not s.repulsive:
            M = problem.jacobian(z)
        else:
            f = problem.grid.free
            H, A, B = problem.film_blocks(z)
            K = problem.K
            d = repulsion.derivative(H, s.Cr, s.Lr)
            S = -d[:, None] * K
            S[np.diag_indices_from(S)] += 1.0
            M = S                                   # boundary rows S_b stay as they are
            Mf = A @ S[f] + s.lam * (B @ K)
            if s.permeable:
                Dc = problem.pore_block()
                Mf[:, f] += Dc
                act = np.flatnonzero(np.abs(d[f]) > 1e-10 * np.abs(d).max())   # contact zone only
                Mf -= (Dc[:, act] * d[f][act]) @ K[f[act]]
            M[f] = Mf
            self._A = problem.film_pressure_block(A)
            self._B, self._d, self._K, self._lam = B, d, K, s.lam
            self._f, self._n = f, f.size
        M = M.astype(self.dtype, copy=False)
        # entries below 1e-20 of the largest (exp(−H/L_r) far from contact) are noise here but
        # become denormals in the elimination (the LU three times slower): module docstring
        M[np.abs(M) < 1e-20 * np.abs(M).max()] = 0.0
        self._lu = sla.lu_factor(M, check_finite=False)
        return M.shape[0]

    def _lu_solve(self, rhs):
        return sla.lu_solve(self._lu, rhs.astype(self.dtype), check_finite=False).astype(float)

    def apply(self, r):
        """≈ J⁻¹ r (exact at the factorisation iterate, up to single precision)."""
        if not self._repulsive:
            return self._lu_solve(r)
        n, f, d = self._n, self._f, self._d
        r1, r2 = r[:n], r[n:]
        dr2 = d * r2
        rhs = dr2.copy()
        rhs[f] = self._lam * (r1 - self._B @ r2) + self._A @ dr2[f]
        u = self._lu_solve(rhs)
        Ku = self._K @ u
        v1 = (u - d * Ku - dr2)[f] / self._lam
        return np.concatenate([v1, r2 + Ku])
