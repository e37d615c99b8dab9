"""Perfect tracking control: the multirate feedforward of the seed, eq. (9)-(10) (Fujimoto).

The frame period is T_f = T_r = n·T_u with n = 2, the order of the plant.  Over one
frame the nominal model at the fast rate gives x[i+1] = A x[i] + B u[i] (eq. (9)) with
A = A_md^n and B = [A_md^{n-1} B_md … B_md] (n×n, invertible).  Eq. (10) with
F = −B⁻¹A, K = B⁻¹ gives u₀[i] = B⁻¹(x_d[i+1] − A x_d[i]): the n inputs of frame i that
carry the nominal model exactly from x_d[i] to x_d[i+1].  The model state x₀ between
frame instants (the output N·K of eq. (10)) is the nominal model run on u₀; the LQ
feedback acts on x̂ − x₀.  x_d = [r, ṙ] at the frame instants.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_FRAME = 2  # n: inputs per frame = plant order


@dataclass(frozen=True)
class Feedforward:
    amd: np.ndarray  # (2, 2) fast-rate nominal model
    bmd: np.ndarray  # (2,)

    @property
    def lifted(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of eq. (9) over one frame."""
        a = np.linalg.matrix_power(self.amd, N_FRAME)
        cols = [np.linalg.matrix_power(self.amd, N_FRAME - 1 - j) @ self.bmd
                for j in range(N_FRAME)]
        return a, np.column_stack(cols)

    def plan(self, xd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u₀, x₀) at every fast sample from frame-instant states xd of shape (frames+1, 2).

        u₀ has N_FRAME·frames entries; x₀ has the nominal state at each fast sample,
        equal to xd at every frame instant.
        """
        a, b = self.lifted
        u = np.linalg.solve(b, (xd[1:] - xd[:-1] @ a.T).T).T  # (frames, n)
        frames = xd.shape[0] - 1
        x0 = np.empty((frames, N_FRAME, 2))
        x = xd[:-1].copy()
        for j in range(N_FRAME):
            x0[:, j] = x
            x = x @ self.amd.T + np.outer(u[:, j], self.bmd)
        return u.reshape(-1), x0.reshape(-1, 2)
