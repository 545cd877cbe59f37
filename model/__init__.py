"""The built-in planners (DESIGN.md §5): the LiDAR BEV planner and two reference planners.

They implement :class:`curation.planner.Planner` and are registered under the ``activead.planners``
entry-point group as ``lidar-bev``, ``constant-velocity`` and ``ego-mlp``.
"""
