"""NumPy-only pieces that run with no JAX installed (the onboard side of jaxheading)."""

from jaxheading.runtime.moore import moore_boundary

__all__ = ["moore_boundary"]
