"""`verify soundness`: a property-based search for unsound bounds, from the command line.

Draws (network, box) cases with `reach.testing`'s hypothesis strategies (or boxes only, for a
given model), runs `reach.testing.check_sound` for every domain asked for, and saves each case
that left the bounds to a JSON file (weights as exact float64 reprs: no pickle) that `--replay`
re-checks. A clean campaign is evidence, not proof: it reports how many cases and points it tried.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from reach import Affine, Box, Network
from reach.files import atomic_write_text, find_bool, json_loads, read_user_text

__all__ = ["campaign", "save_cases", "load_cases", "replay"]


def _net_to_dict(net: Network) -> dict:
    return {"weights": [l.W.tolist() for l in net.layers], "biases": [l.b.tolist() for l in net.layers],
            "relu": [bool(l.relu) for l in net.layers]}


def _net_from_dict(d: dict) -> Network:
    if not isinstance(d, dict) or not all(isinstance(d.get(k), list) for k in ("weights", "biases", "relu")):
        raise ValueError("network must be an object with lists 'weights', 'biases' and 'relu'")
    if not len(d["weights"]) == len(d["biases"]) == len(d["relu"]):
        raise ValueError("network: 'weights', 'biases' and 'relu' differ in length")
    for k in ("weights", "biases"):
        if (at := find_bool(d[k])) is not None:
            raise ValueError(f"network {k}{at} is a boolean, expected a number")
    return Network([Affine(torch.tensor(W, dtype=torch.float64), torch.tensor(b, dtype=torch.float64), bool(r))
                    for W, b, r in zip(d["weights"], d["biases"], d["relu"])])


def campaign(domains: list[str], examples: int, seed: int, model: Network | None = None) -> tuple[dict, list]:
    """Per domain {"examples", "points", "violations"} and the list of violating cases."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed

    from reach.testing import boxes, check_sound, network_and_box

    stats = {d: {"examples": 0, "points": 0, "violations": 0, "worst": 0.0} for d in domains}
    cases: list[dict] = []
    strat = network_and_box() if model is None else boxes(model.input_dim).map(lambda b: (model, b))

    @hseed(seed)
    @settings(max_examples=examples, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(strat)
    def run(case):
        net, box = case
        for d, rep in zip(domains, check_sound(net, box, list(domains), seed=seed)):
            s = stats[d]
            s["examples"] += 1
            s["points"] += rep.points
            if not rep.ok:
                s["violations"] += 1
                s["worst"] = max(s["worst"], rep.violation)
                cases.append({"domain": d, "violation": rep.violation, "found_by": rep.found_by,
                              "input": rep.input.tolist(), "output_index": rep.output_index,
                              "eval_dtype": str(rep.eval_dtype).removeprefix("torch."),
                              "network": _net_to_dict(net), "box": box.to_dict()})

    run()
    return stats, cases


def save_cases(path: str | Path, cases: list[dict]) -> None:
    atomic_write_text(path, json.dumps({"format": "verify.soundness", "version": 1, "cases": cases}))


def load_cases(path: str | Path) -> list[dict]:
    """Cases from a file written by `save_cases`; ValueError with the problem otherwise."""
    path = Path(path)
    text = read_user_text(path, "soundness case file")
    try:
        d = json_loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a soundness case file (not valid JSON: {e.msg})") from None
    if not isinstance(d, dict) or d.get("format") != "verify.soundness" or not isinstance(d.get("cases"), list):
        raise ValueError(f"{path}: not a soundness case file (expected format 'verify.soundness')")
    return d["cases"]


def replay(cases: list[dict], where: str = "<cases>") -> list[tuple[dict, object]]:
    """Re-check every saved case with its domain, the saved input among the points tried."""
    from reach.testing import candidate_points, check_sound

    import reach

    out = []
    for k, c in enumerate(cases):
        case = f"{where}: case {k}"
        if not isinstance(c, dict):
            raise ValueError(f"{case} is {type(c).__name__}, expected an object")
        for key in ("domain", "network", "box", "input"):
            if key not in c:
                raise ValueError(f"{case} has no {key!r}")
        dom = c["domain"]
        if not isinstance(dom, str) or dom not in reach.DOMAINS:
            raise ValueError(f"{case}: domain {json.dumps(dom)[:60]} is not a domain name; "
                             f"available: {', '.join(sorted(reach.DOMAINS))}")
        try:
            net = _net_from_dict(c["network"])
            box = Box.from_dict(c["box"])
            where_bool = find_bool(c["input"])
            if where_bool is not None:
                raise ValueError(f"input{where_bool} is a boolean, expected a number")
            x = torch.tensor([c["input"]], dtype=torch.float64)
        except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as e:
            raise ValueError(f"{case} is malformed ({str(e).splitlines()[0][:160] if str(e) else type(e).__name__})") from None
        if box.lower.dim() != 1 or box.dim != net.input_dim:
            raise ValueError(f"{case}: the box has shape {tuple(box.shape)} but the network has {net.input_dim} inputs")
        if x.shape != (1, net.input_dim):
            raise ValueError(f"{case}: the input has {x.numel()} values but the network has {net.input_dim} inputs")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{case}: the input is not finite")
        if not bool(box.contains(x[0])):
            # a point outside the box says nothing about the box's bounds: bad input, not a violation
            raise ValueError(f"{case}: the saved input lies outside the saved box")
        pts = {"saved": x, **candidate_points(net, box)}
        out.append((c, check_sound(net, box, dom, points=pts)))
    return out
