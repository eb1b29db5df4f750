"""The MCAP rollout archive: ``RolloutWriter`` (actors write), ``iter_episodes`` (read back).

See ``format.py`` for the layout and docs/archive.md for the guide.
"""

from protocol.archive.reader import (
    ArchiveError,
    Episode,
    EpisodeInfo,
    iter_episodes,
    load_episode,
    read_infos,
)
from protocol.archive.writer import RolloutWriter

__all__ = ["ArchiveError", "Episode", "EpisodeInfo", "RolloutWriter", "iter_episodes", "load_episode", "read_infos"]
