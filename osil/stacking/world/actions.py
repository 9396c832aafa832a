"""The stacking action: 4-D and continuous, (dx, dy, dz, grip) in [-1, 1].

The motion is scaled by the task's ``max_delta`` per control step; the grip command is binary
(``grip >= 0`` opens, :mod:`osil.stacking.world.task`). The discrete policy head's grid over
these actions is ``osil.stacking.learning.network.ActionGrid``, its one definition.
"""

ACTION_DIM = 4
