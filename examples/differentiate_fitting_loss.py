"""Differentiate a loss of a fitted closed curve with respect to the data points.

    python examples/differentiate_fitting_loss.py

A noisy lumen cross-section (20 points, mm) is fitted by closed cubic least squares
(`approximate_closed`, a direct lineax solve) and by optimistix Gauss-Newton (implicit adjoint).
The loss is the squared difference between the fitted curve's enclosed area and a target
area: the kind of term a gradient-based shape-fitting experiment optimizes. `jax.grad` goes
through the linear solve; the gradient is checked against central finite differences, and a
few gradient steps move the *data* so that the fitted curve reaches the target area.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from aortaiga.fitting import FitOptions, approximate_closed
from aortaiga.splines import design_matrix

N_CONTROL, DEGREE = 10, 3
T = jnp.linspace(0.0, float(N_CONTROL), 400, endpoint=False)  # dense parameters around the curve


def enclosed_area(points_2d: jax.Array, solver=None) -> jax.Array:
    """Area (mm^2) enclosed by the closed least-squares fit of ``points_2d`` (m, 2)."""
    fit = approximate_closed(points_2d, N_CONTROL, DEGREE, parametrization="uniform",
                             options=FitOptions(solver=solver))
    B = design_matrix(fit.knots, DEGREE, T * fit.knots[-DEGREE - 1] / N_CONTROL, periodic=True)
    c = B @ fit.control_points[:N_CONTROL]
    x, y = c[:, 0], c[:, 1]
    return 0.5 * jnp.sum(x * jnp.roll(y, -1) - jnp.roll(x, -1) * y)  # shoelace


def main() -> None:
    rng = np.random.default_rng(0)
    angles = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    points = np.c_[12.0 * np.cos(angles), 10.0 * np.sin(angles)] + rng.normal(0, 0.2, (20, 2))
    target = np.pi * 12.0 * 12.0

    def loss(p, solver=None):
        return (enclosed_area(p, solver) - target) ** 2 / target**2

    x = jnp.asarray(points)
    g = jax.grad(loss)(x)
    h = 1e-6
    e = np.zeros_like(points)
    e[3, 1] = h
    fd = (loss(jnp.asarray(points + e)) - loss(jnp.asarray(points - e))) / (2 * h)
    print(f"area of the fit: {float(enclosed_area(x)):.3f} mm^2 (target {target:.3f})")
    print(f"d loss / d y_3: jax.grad {float(g[3, 1]):.6e}, finite difference {float(fd):.6e}")
    g_gn = jax.grad(lambda p: loss(p, optx.GaussNewton(rtol=1e-10, atol=1e-10)))(x)
    print(f"Gauss-Newton (implicit adjoint) gradient agrees to {float(jnp.max(jnp.abs(g_gn - g))):.2e}")
    # A few gradient steps on the data points themselves.
    step = 0.5 * float(target)
    for it in range(6):
        x = x - step * jax.grad(loss)(x)
        print(f"step {it + 1}: area {float(enclosed_area(x)):.3f} mm^2, loss {float(loss(x)):.3e}")


if __name__ == "__main__":
    main()
