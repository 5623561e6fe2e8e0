"""Shape-annotated array aliases used across the library (jaxtyping).

``T`` is the number of samples, ``n`` the number of joints.
"""

from jaxtyping import Array, ArrayLike, Float

Scalar = Float[ArrayLike, ""]
GainLeaf = Float[ArrayLike, "*n"]  # a scalar (broadcast to every joint) or one value per joint
JointVector = Float[Array, "n"]
JointMatrix = Float[Array, "n n"]
Series = Float[Array, "T n"]

__all__ = ["Array", "ArrayLike", "GainLeaf", "JointMatrix", "JointVector", "Scalar", "Series"]
