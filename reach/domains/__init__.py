"""Abstract domains for ReLU networks, each one file, all registered by name in `DOMAINS`, with
the plug-ins installed packages declare under the entry-point group `reach.domains`."""

from .alpha import AlphaCrown
from .base import DOMAINS, ENTRY_POINT_GROUP, Domain, DomainRegistry, Result, bounds, get_domain, register_domain
from .deeppoly import DeepPoly, LinearBounds, NativeDeepPoly
from .interval import Interval, NativeInterval
from .lp import LP, DeepPolyLP, LPSolveError
from .zonotope import Zonotope, ZonotopeState

register_domain("interval", Interval)
register_domain("zonotope", Zonotope)
register_domain("deeppoly", DeepPoly)
register_domain("lp", LP)
register_domain("deeppoly+lp", DeepPolyLP)
register_domain("alpha-crown", AlphaCrown)
register_domain("interval-native", NativeInterval)
register_domain("deeppoly-native", NativeDeepPoly)

__all__ = [
    "DOMAINS", "DomainRegistry", "ENTRY_POINT_GROUP", "Domain", "Result", "bounds", "get_domain", "register_domain",
    "Interval", "NativeInterval", "NativeDeepPoly", "Zonotope", "ZonotopeState", "DeepPoly", "LinearBounds", "LP", "DeepPolyLP", "LPSolveError", "AlphaCrown",
]
