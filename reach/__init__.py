"""reach: sound reachability bounds for feed-forward ReLU networks.

    import reach
    net = reach.Network.from_torch(module)
    out = reach.bounds(net, reach.Box(lower, upper), domain="deeppoly")   # a reach.Box
    res = reach.check(net, input_box, target_box)        # .verdict: holds / violated / unknown
    ex = reach.exact_bounds(net, box)                    # MILP reference, with witness inputs

Domains by name in `reach.DOMAINS`, with those that installed packages declare under the
entry-point group `reach.domains` (read on first use; see docs/reach.md). Every bound is sound
for the network as torch evaluates it in float32 and float64 unless `sound=False` (see
docs/reach.md). `reach` imports nothing from the other packages of this project.
"""

from .box import Box
from .domains import (DOMAINS, LP, AlphaCrown, DeepPoly, DeepPolyLP, Domain, DomainRegistry, Interval, LPSolveError, Result, Zonotope,
                      bounds, get_domain, register_domain)
from .network import Affine, Network, NetworkFormatError
from .bab import CheckResult, RatioResult, check, split_by_ratio
from .exact import ExactBox, exact_bounds
from .property import LinearProperty

__all__ = [
    "Box", "Network", "Affine", "NetworkFormatError",
    "DOMAINS", "DomainRegistry", "Domain", "Result", "bounds", "get_domain", "register_domain",
    "Interval", "Zonotope", "DeepPoly", "AlphaCrown", "LP", "DeepPolyLP", "LPSolveError",
    "LinearProperty", "check", "CheckResult", "split_by_ratio", "RatioResult", "exact_bounds", "ExactBox",
]
