"""A point covariance kept as factors that scale with the network, never as a dense 3N x 3N.

The adjustment's point covariance (`sparse_covariance`) is the covariance of

    x = Sel( T y + W z_w ),   y = B z_b + E L^-T z_c + U z_u,   T = I + A Bt^T,

with z_b, z_c, z_u, z_w independent standard normal vectors and

- ``B``: (P, 3, 3) lower-triangular per-point factors (the point blocks of the normal
  equations, inverted: what a point's error would be with the cameras held), mm;
- ``E``: (3P, m) sparse point-camera coupling (``-V^-1 W^T``, nonzero where a point is seen
  by the camera parameter's image, or on shared intrinsics), and ``L`` (m, m) the lower Cholesky
  factor of the reduced camera system (the Schur complement over the point blocks): the camera
  part's error ``L^-T z_c`` back-substituted into the points;
- ``U``: (3P, k) a low-rank term (the calibration's consider parameters, k <= 24), mm;
- ``T``: identity plus a low-rank (q columns) transform (the inner-constraint datum, the bar
  scale's error and the projection back onto the panel's datum), and ``W`` (3P, kw) low-rank
  terms added after it (the bar certificates);
- ``Sel``: the output points (indices into the P network points, output order).

Storage is O(P) (plus m^2 for L, m ~ 6 per station), draws cost one triangular solve and one
sparse product, per-point 3 x 3 marginals one pass over the points; `dense` builds the
(3N, 3N) matrix only when asked (small networks, benches, the equality test).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.linalg import solve_triangular

# Points per chunk when forming the camera part of the marginals (bounds a (m, 3 * chunk) block).
_CHUNK = 2048


@dataclass(frozen=True)
class FactoredCovariance:
    """Covariance of N output points as factors over P network points (module docstring).

    Attributes:
        point_factor: (P, 3, 3) float64 lower-triangular B_i, mm.
        coupling: (3P, m) scipy.sparse CSR E, mm per unit of the camera part.
        camera_factor: (m, m) float64 lower-triangular L.
        lowrank: (3P, k) float64 U, mm.
        transform_a, transform_b: (3P, q) float64 A and Bt of T = I + A Bt^T.
        post: (3P, kw) float64 W, mm.
        rows: (N,) int64 output points (indices into the P network points).
    """

    point_factor: np.ndarray
    coupling: sp.csr_matrix
    camera_factor: np.ndarray
    lowrank: np.ndarray
    transform_a: np.ndarray
    transform_b: np.ndarray
    post: np.ndarray
    rows: np.ndarray

    @property
    def n_network(self) -> int:
        return len(self.point_factor)

    @property
    def n_points(self) -> int:
        return len(self.rows)

    @property
    def rank(self) -> int:
        """Rank of the output covariance: 3N less the 6 datum directions (upper bound)."""
        return max(3 * self.n_points - 6, 0)

    # The smallest eigenvalue of a free-network covariance is 0 (its datum directions).
    min_eigenvalue_mm2 = 0.0

    @property
    def n_stored(self) -> int:
        """Number of stored numbers (for the size figures of bench/scale.py)."""
        m = len(self.camera_factor)
        return int(
            6 * self.n_network
            + self.coupling.nnz
            + m * (m + 1) // 2
            + self.lowrank.size
            + self.transform_a.size
            + self.transform_b.size
            + self.post.size
        )

    def _output_coords(self) -> np.ndarray:
        return (3 * self.rows[:, None] + np.arange(3)).reshape(-1)

    def transformed(self, a: np.ndarray, b: np.ndarray) -> FactoredCovariance:
        """Left-compose (I + a b^T) (3P, j each) with T, and apply it to the post terms."""
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        # (I + a b^T)(I + A Bt^T) = I + [a, A + a (b^T A)] [b, Bt]^T
        new_a = np.hstack([a, self.transform_a + a @ (b.T @ self.transform_a)])
        new_b = np.hstack([b, self.transform_b])
        post = self.post + a @ (b.T @ self.post)
        return replace(self, transform_a=new_a, transform_b=new_b, post=post)

    def with_post(self, w: np.ndarray) -> FactoredCovariance:
        """Add a low-rank term (3P, j) after the transform."""
        return replace(self, post=np.hstack([self.post, np.asarray(w, dtype=np.float64)]))

    def selected(self, rows: np.ndarray) -> FactoredCovariance:
        """The same covariance for output points ``rows`` (indices into the current outputs)."""
        return replace(self, rows=self.rows[np.asarray(rows, dtype=np.int64)])

    def _y_times(self, m: np.ndarray) -> np.ndarray:
        """Cov(y) @ m for m (3P, j), without forming Cov(y)."""
        p = self.n_network
        b = self.point_factor
        mp = m.reshape(p, 3, -1)
        local = np.einsum("pij,pkj,pkl->pil", b, b, mp).reshape(3 * p, -1)
        cam = solve_triangular(self.camera_factor, self.coupling.T @ m, lower=True)
        cam = self.coupling @ solve_triangular(self.camera_factor, cam, lower=True, trans="T")
        return local + cam + self.lowrank @ (self.lowrank.T @ m)

    def times(self, m: np.ndarray) -> np.ndarray:
        """Cov(x) @ m over all P network points (3P, j), whatever the output selection."""
        t_m = m + self.transform_b @ (self.transform_a.T @ m)  # T^T m
        out = self._y_times(t_m)
        return out + self.transform_a @ (self.transform_b.T @ out) + self.post @ (self.post.T @ m)

    def blocks(self) -> np.ndarray:
        """(N, 3, 3) marginal covariance of each output point, mm^2."""
        p = self.n_network
        b = self.point_factor
        cov_y = np.einsum("pij,pkj->pik", b, b)
        for start in range(0, p, _CHUNK):
            stop = min(p, start + _CHUNK)
            part = self.coupling[3 * start : 3 * stop].toarray()  # (3c, m)
            g = solve_triangular(self.camera_factor, part.T, lower=True).reshape(
                -1, stop - start, 3
            )
            cov_y[start:stop] += np.einsum("mpi,mpj->pij", g, g)
        u = self.lowrank.reshape(p, 3, -1)
        cov_y += np.einsum("pik,pjk->pij", u, u)
        a = self.transform_a.reshape(p, 3, -1)
        sb = self._y_times(self.transform_b).reshape(p, 3, -1)  # Cov(y) Bt
        mid = self.transform_b.T @ self._y_times(self.transform_b)  # Bt^T Cov(y) Bt
        cov = (
            cov_y
            + np.einsum("piq,pjq->pij", a, sb)
            + np.einsum("piq,pjq->pij", sb, a)
            + np.einsum("piq,qr,pjr->pij", a, mid, a)
        )
        w = self.post.reshape(p, 3, -1)
        cov += np.einsum("pik,pjk->pij", w, w)
        out = cov[self.rows]
        return 0.5 * (out + np.transpose(out, (0, 2, 1)))

    def sigmas(self) -> np.ndarray:
        """(N, 3) standard deviations sx, sy, sz of the output points, mm."""
        d = np.diagonal(self.blocks(), axis1=1, axis2=2)
        return np.sqrt(np.clip(d, 0.0, None))

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n, N, 3) joint draws of the output points' errors, mm (one generator, fixed order)."""
        p, m = self.n_network, len(self.camera_factor)
        z_b = rng.standard_normal((n, p, 3))
        z_c = rng.standard_normal((m, n))
        z_u = rng.standard_normal((self.lowrank.shape[1], n))
        z_w = rng.standard_normal((self.post.shape[1], n))
        y = np.einsum("pij,npj->pin", self.point_factor, z_b).reshape(3 * p, n)
        y += self.coupling @ solve_triangular(self.camera_factor, z_c, lower=True, trans="T")
        y += self.lowrank @ z_u
        x = y + self.transform_a @ (self.transform_b.T @ y) + self.post @ z_w
        return x[self._output_coords()].T.reshape(n, self.n_points, 3)

    def dense(self) -> np.ndarray:
        """(3N, 3N) covariance of the output points, mm^2: only when asked (small networks)."""
        p = self.n_network
        eye = np.zeros((3 * p, 3 * self.n_points))
        eye[self._output_coords(), np.arange(3 * self.n_points)] = 1.0
        # Cov(x) = Sel (T Cov(y) T^T + W W^T) Sel^T, with T^T Sel^T = Sel^T + Bt (A^T Sel^T).
        t_sel = eye + self.transform_b @ self.transform_a[self._output_coords()].T
        out = t_sel.T @ self._y_times(t_sel)
        w = self.post[self._output_coords()]
        out = out + w @ w.T
        return 0.5 * (out + out.T)
