"""One damped least-squares solver (Levenberg–Marquardt with a forward-difference Jacobian) for
the few-parameter fits of this folder: the camera fit, the camera JSON conversions and the
tracker's lens-distortion models."""
from __future__ import annotations

import math
from typing import Callable

import numpy as np


def levenberg_marquardt(residual: Callable[[np.ndarray], np.ndarray], p0: np.ndarray,
                        scale: np.ndarray | None = None, iters: int = 40) -> np.ndarray:
    """Minimise ‖residual(p)‖² from `p0`.

    The Jacobian is taken by forward differences with steps 1e-6·scale (per parameter; without
    `scale`, 1e-6·max(1, |p|) at the current point). The damping is Marquardt's (the diagonal of
    JᵀJ); a rejected step raises it tenfold, an accepted one lowers it threefold. It stops when
    no step lowers the cost, when the cost falls by less than a relative 1e-9, or after `iters`
    iterations. A residual with non-finite values counts as infinitely costly."""
    p = np.asarray(p0, dtype=np.float64).copy()
    r = residual(p)
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(iters):
        h = 1e-6 * (np.asarray(scale, np.float64) if scale is not None else np.maximum(1.0, np.abs(p)))
        jac = np.empty((r.size, p.size))
        for i in range(p.size):
            q = p.copy()
            q[i] += h[i]
            jac[:, i] = (residual(q) - r) / h[i]
        jtj = jac.T @ jac
        g = jac.T @ r
        diag = np.diag(jtj).copy()
        diag[diag <= 0] = 1e-12
        improved, rel = False, 0.0
        for _ in range(10):
            try:
                step = -np.linalg.solve(jtj + lam * np.diag(diag), g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            p_new = p + step
            r_new = residual(p_new)
            c_new = float(r_new @ r_new) if np.all(np.isfinite(r_new)) else math.inf
            if c_new < cost:
                rel = (cost - c_new) / max(cost, 1e-300)
                p, r, cost = p_new, r_new, c_new
                lam = max(lam / 3.0, 1e-9)
                improved = True
                break
            lam *= 10.0
        if not improved or rel < 1e-9 or cost < 1e-24:
            break
    return p
