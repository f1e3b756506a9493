"""jaxcsdac: an end-to-end JAX trainer for CSDAC (Cascade Stable Double Actor-Critic)."""

__version__ = "0.1.0"
