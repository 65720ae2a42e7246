"""sb3-simplified-q: Simplified Q and offline-to-online RL from scarce demonstrations for Stable-Baselines3."""

from sb3_simplified_q.bc import BC
from sb3_simplified_q.common.evaluation import evaluate_policy_success
from sb3_simplified_q.data.buffers import DemoReplayBuffer, DictDemoReplayBuffer
from sb3_simplified_q.data.datasets import (
    DemoDataError,
    DemoDataset,
    Episode,
    RecordEpisodes,
    load_robomimic_hdf5,
    record_episodes,
    write_robomimic_hdf5,
)
from sb3_simplified_q.data.sources import load_demos
from sb3_simplified_q.simplified_q import CQL, DR3, SACLN, CrossQCQL, SimplifiedQ

__version__ = "0.1.0"

#: Every algorithm of the package by its short name (the names used by the RL Zoo integration)
ALGOS = {
    "simplified_q": SimplifiedQ,
    "cql": CQL,
    "dr3": DR3,
    "sac_ln": SACLN,
    "crossq_cql": CrossQCQL,
    "bc": BC,
}

__all__ = [
    "ALGOS",
    "BC",
    "CQL",
    "DR3",
    "SACLN",
    "CrossQCQL",
    "DemoDataError",
    "DemoDataset",
    "DemoReplayBuffer",
    "DictDemoReplayBuffer",
    "Episode",
    "RecordEpisodes",
    "SimplifiedQ",
    "__version__",
    "evaluate_policy_success",
    "load_demos",
    "load_robomimic_hdf5",
    "record_episodes",
    "write_robomimic_hdf5",
]
