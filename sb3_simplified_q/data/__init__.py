"""Data: demonstration datasets and their formats, demo sources, replay buffers and the latent cache.

- ``datasets``: episodes in memory, robomimic-format HDF5 (read, atomic write), recorders, validation against an env
- ``sources``: what ``demos=`` accepts (HDF5 files, Minari datasets), ``load_demos``
- ``minari_io``: Minari datasets in and out, through ``minari`` (the ``minari`` extra)
- ``buffers``: the demo/online replay buffers; ``latent_cache``: the buffer of a frozen image encoder's latents
"""

from sb3_simplified_q.data.buffers import DemoReplayBuffer, DictDemoReplayBuffer, EpisodeStore
from sb3_simplified_q.data.datasets import (
    DemoDataError,
    DemoDataset,
    Episode,
    RecordEpisodes,
    load_robomimic_hdf5,
    record_episodes,
    rescale_actions,
    validate_dataset,
    write_robomimic_hdf5,
)
from sb3_simplified_q.data.sources import DemoSource, load_demos

__all__ = [
    "DemoDataError",
    "DemoDataset",
    "DemoReplayBuffer",
    "DemoSource",
    "DictDemoReplayBuffer",
    "Episode",
    "EpisodeStore",
    "RecordEpisodes",
    "load_demos",
    "load_robomimic_hdf5",
    "record_episodes",
    "rescale_actions",
    "validate_dataset",
    "write_robomimic_hdf5",
]
