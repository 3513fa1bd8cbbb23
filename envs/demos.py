"""Expert demonstrations: collect with a TorchRL ``Collector``, store flat on disk, cache, load, replay.

This module is the one import for all of it; the parts live by responsibility in ``envs/demo_dataset.py``
(``DemoDataset``: open and check a cached folder), ``envs/demo_collection.py`` (``collect_demos`` and its cache
key), ``envs/demo_replay.py`` (``replay_episode``) and ``envs/demo_reuse.py`` (a request served from a cached set
of the same episodes with other observations: read as it is, or replayed).

Layout (docs/CONVENTIONS.md, "Demonstrations"): one row per transition, rows grouped by episode::

    row:   episode  step  <obs keys> (o_t)   action (a_t)   reward (r after a_t)   success (of o_t)  is_terminal_obs
           e        0     o_0                a_0            r_1                    False             False
           ...
           e        L-1   o_{L-1}            a_{L-1}        r_L                    ...               False
           e        L     o_L (final obs)    0              0                      success of o_L    True

The observation after the action in row ``t`` is row ``t+1``: next observations are never stored twice.
``success`` is the env's per-observation flag (``success`` of ``o_t``), so row ``t+1`` holds the success reached by
``a_t``. Controller extras (e.g. Adroit's desired joint configuration) are stored as ``("expert", name)``.

On disk (``<cache>/<task>/<key>/``): ``storage/`` is a TensorDict memory map written through a
``ReplayBuffer(LazyMemmapStorage)``; ``metadata.json`` holds the config, creation time, episode lengths, seeds,
success statistics, a column manifest (file sizes) and a SHA-256 of every column, checked on every load (caches
written before per-column checksums carry one over episode, step and action only, which is what they check). The
key is a hash of
everything that changes the data (task, env kwargs, episodes, seed, success rule, expert version); the same key
is reused, never overwritten: a new collection is written to a temporary folder and renamed into place.

Episode seeds: ``make_env(task, seed=seed)`` draws one episode seed per reset; each stored episode records its
``episode_seed`` so that :func:`replay_episode` re-runs its actions from the same initial state (these simulators
replay exactly) -- e.g. to render extra camera views later.
"""

from __future__ import annotations

from envs.cache_files import METADATA_FILE
from envs.demo_collection import (
    collect_demos,
    default_action_noise,
    demo_cache_key,
    demo_config,
    expert_version,
    longest_success_run,
    success_held_at,
)
from envs.demo_dataset import DEFAULT_CACHE, EXECUTED_ACTION, FORMAT_VERSION, DemoDataset, demo_cache_dir
from envs.demo_replay import replay_episode

__all__ = [
    "DEFAULT_CACHE",
    "EXECUTED_ACTION",
    "FORMAT_VERSION",
    "METADATA_FILE",
    "DemoDataset",
    "collect_demos",
    "default_action_noise",
    "demo_cache_dir",
    "demo_cache_key",
    "demo_config",
    "expert_version",
    "longest_success_run",
    "replay_episode",
    "success_held_at",
]
