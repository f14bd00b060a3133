"""elbow-jax: learning torque control of an elbow joint, in JAX."""

__version__ = "0.1.0"
