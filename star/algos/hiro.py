"""HIRO: two levels; the high level (the Tutor class, conditioned on the task goal and rewarded
by the extrinsic reward summed over its window) picks psi-space subgoals every l steps, with the
off-policy correction."""
from .base import HierarchicalAgent


class HIRO(HierarchicalAgent):
    use_commander, use_tutor, tutor_context = False, True, "goal"
