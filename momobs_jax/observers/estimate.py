"""What an observer returns at each sample."""

from __future__ import annotations

from typing import NamedTuple

from momobs_jax._types import Series


class Estimate(NamedTuple):
    """Observer outputs; from :func:`momobs_jax.observe` each field is ``(T, n)``.

    Attributes:
      tau_ext: the estimated external torque at each sample (``r_k`` for the first-order
        observer, ``sigma_k`` for SOSM/SOSML).
      p_hat: the observer's momentum estimate at each sample (for the first-order observer
        the integral model ``p_0 + I_k`` of eq. 5).
      p_hat_dot: the observer's own right-hand side ``d p_hat / dt`` at each sample (eqs. 7a,
        10a; for the first-order observer the integrand of eq. 5), used for the joint
        acceleration estimate of eq. (9).
    """

    tau_ext: Series
    p_hat: Series
    p_hat_dot: Series
