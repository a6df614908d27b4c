"""GARA: STAR without the Tutor; the Controller is sent to the centre of the target box."""
from .base import HierarchicalAgent


class GARA(HierarchicalAgent):
    use_commander, use_tutor = True, False
