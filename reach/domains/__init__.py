"""Abstract domains for ReLU networks, each one file, all registered by name in `DOMAINS`."""

from .base import DOMAINS, Domain, Result, bounds, get_domain, register_domain
from .deeppoly import DeepPoly, LinearBounds
from .interval import Interval
from .lp import LP, DeepPolyLP, LPSolveError
from .zonotope import Zonotope, ZonotopeState

register_domain("interval", Interval)
register_domain("zonotope", Zonotope)
register_domain("deeppoly", DeepPoly)
register_domain("lp", LP)
register_domain("deeppoly+lp", DeepPolyLP)

__all__ = [
    "DOMAINS", "Domain", "Result", "bounds", "get_domain", "register_domain",
    "Interval", "Zonotope", "ZonotopeState", "DeepPoly", "LinearBounds", "LP", "DeepPolyLP", "LPSolveError",
]
