"""STAR: Commander (tabular Q over the partition) + Tutor (TD3 subgoals toward the target box)
+ Controller (TD3), with reachability-aware refinement of the partition after each episode."""
from .base import HierarchicalAgent


class STAR(HierarchicalAgent):
    use_commander, use_tutor, tutor_context = True, True, "box"
