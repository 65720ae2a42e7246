from sb3_simplified_q.bc.bc import BC
from sb3_simplified_q.bc.policies import BCPolicy, CnnBCPolicy, MultiInputBCPolicy

__all__ = ["BC", "BCPolicy", "CnnBCPolicy", "MultiInputBCPolicy"]
