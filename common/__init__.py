"""The bottom layer: simulator-free helpers that envs, encoders, world models and agents share.

``camera_geometry`` (the one camera convention's maths), ``voxel`` (point cloud -> voxel grid), ``normalizer`` (the
min-max normaliser fitted on demos), ``lazy_exports`` (PEP 562 package exports), ``figures`` (saving a
matplotlib figure), ``run_failure`` (``RunFailure``: the run was stopped from outside, one line from a recipe) and
``env_workers`` (the ``ParallelEnv`` worker watchdog of the evaluation and the demo collection). Each needs only
torch / numpy (matplotlib for figures, TorchRL for env_workers) and imports nothing else of rl4d, so a layer above
may use it without pulling in the simulators (``tests/test_layering.py`` checks the direction).
"""
