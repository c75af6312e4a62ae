"""Constant-velocity Kalman filter baseline (Table I's CV): no training.

State [x, y, vx, vy] at 5 Hz (dt = 0.2 s), white-acceleration process noise and
isotropic position noise:

* ``accel_std_ft_s2`` = 3.0 ft/s^2 (about 0.9 m/s^2), process noise;
* ``pos_std_ft`` = 1.0 ft, measurement noise of NGSIM positions.

The filter starts from the first point and the first finite-difference velocity, runs
over the 16 history points and extrapolates 25 steps at constant velocity. On a
noise-free constant-velocity track every innovation is zero, so the prediction is exact.
The gain sequence does not depend on the data and is computed once per call.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

Array = jax.Array

__all__ = ["ConstantVelocityKF"]


class ConstantVelocityKF(nn.Module):
    dt: float = 0.2
    accel_std_ft_s2: float = 3.0
    pos_std_ft: float = 1.0
    steps: int = 25

    def __call__(self, batch, train: bool = False) -> Array:
        hist = batch.hist  # [B, T, 2]
        dt = self.dt
        f = jnp.array([[1.0, dt], [0.0, 1.0]])
        q = self.accel_std_ft_s2 ** 2 * jnp.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
        r = self.pos_std_ft ** 2
        p0 = jnp.array([[r, r / dt], [r / dt, 2 * r / dt ** 2]])

        # per axis the filter is 1-D position/velocity; both axes share P and the gains
        def cov_step(p, _):
            p = f @ p @ f.T + q
            k = p[:, 0] / (p[0, 0] + r)
            p = p - jnp.outer(k, p[0])
            return p, k

        _, gains = jax.lax.scan(cov_step, p0, None, length=hist.shape[1] - 2)  # [T-2, 2]
        pos, vel = hist[:, 1], (hist[:, 1] - hist[:, 0]) / dt

        def state_step(s, inp):
            k, z = inp
            pos, vel = s
            pos, vel = pos + dt * vel, vel  # predict
            innov = z - pos
            return (pos + k[0] * innov, vel + k[1] * innov), None

        (pos, vel), _ = jax.lax.scan(state_step, (pos, vel), (gains, jnp.swapaxes(hist[:, 2:], 0, 1)))
        k = jnp.arange(1, self.steps + 1, dtype=hist.dtype)[None, :, None]
        return pos[:, None, :] + k * dt * vel[:, None, :]
