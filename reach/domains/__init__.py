"""Abstract domains for ReLU networks, each one file, all registered by name in `DOMAINS`."""

from .base import DOMAINS, Domain, Result, bounds, get_domain, register_domain
from .deeppoly import DeepPoly, LinearBounds
from .interval import Interval
from .zonotope import Zonotope, ZonotopeState

register_domain("interval", Interval)
register_domain("zonotope", Zonotope)
register_domain("deeppoly", DeepPoly)

__all__ = [
    "DOMAINS", "Domain", "Result", "bounds", "get_domain", "register_domain",
    "Interval", "Zonotope", "ZonotopeState", "DeepPoly", "LinearBounds",
]
