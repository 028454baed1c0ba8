"""The one place vpcalib imports jaxopt.

jaxopt is archived upstream and warns on import ("JAXopt is no longer
maintained"); that warning, and only that one, is silenced here.
"""
import warnings

from vpcalib.core import _jax  # noqa: F401  (float64 before jaxopt builds anything)

with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message="JAXopt is no longer maintained",
                            category=DeprecationWarning)
    import jaxopt  # noqa: E402

__all__ = ["jaxopt"]
