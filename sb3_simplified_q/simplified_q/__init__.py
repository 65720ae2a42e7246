from sb3_simplified_q.simplified_q.policies import CnnPolicy, FeatureCritic, MlpPolicy, MultiInputPolicy, SimplifiedQPolicy
from sb3_simplified_q.simplified_q.simplified_q import CQL, DR3, SACLN, CrossQCQL, SimplifiedQ

__all__ = [
    "CQL",
    "DR3",
    "SACLN",
    "CnnPolicy",
    "CrossQCQL",
    "FeatureCritic",
    "MlpPolicy",
    "MultiInputPolicy",
    "SimplifiedQ",
    "SimplifiedQPolicy",
]
