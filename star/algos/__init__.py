"""The algorithms, by name: `make_agent(name, cfg, env)`."""
from .base import Agent, HierarchicalAgent
from .gara import GARA
from .hiro import HIRO
from .hrac import HRAC
from .lesson import LESSON
from .star import STAR

ALGOS = {"star": STAR, "gara": GARA, "hiro": HIRO, "hrac": HRAC, "lesson": LESSON}


def make_agent(name: str, cfg, env):
    try:
        cls = ALGOS[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGOS)}") from None
    return cls(cfg, env)


__all__ = ["ALGOS", "Agent", "HierarchicalAgent", "make_agent", "STAR", "GARA", "HIRO", "HRAC", "LESSON"]
