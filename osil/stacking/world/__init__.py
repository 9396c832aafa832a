"""The stacking world: the composer task and its entities (the Fetch arm, the blocks), layouts,
outcomes, the action format, the scripted demonstrator and rendering. Imports nothing else of
``osil.stacking`` (docs/architecture.md)."""
