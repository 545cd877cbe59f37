"""The motion-aware BEV planner ``motion-bev``: lidar-bev with a velocity head on its detections and
a plan head that reads them (DESIGN.md §5).

The network is :class:`model.net.BEVNet` at width 32 with ``velocity`` and ``agent_plan`` on: the
agent heads also regress each agent's velocity (m/s, ego frame; L1 on its next key frame's
displacement / 0.5 s, weight ``vel_weight``), and the plan head reads, beside the pooled feature
and the ego state, a DeepSets encoding of the ``agent_plan`` top detections scoring at least
``plan_score`` (centre, class, score, velocity; detached, so the plan loss does not train the
detector). Everything else is lidar-bev's: targets, losses, the optimiser loop, labels only
through the Oracle. Why velocity: ``bench/headroom.py`` shows that ground-truth boxes alone buy a
plan head about 1 % of L2, boxes with velocities about 10 % (docs/BENCHMARKS.md, "Planners").
"""

from __future__ import annotations

from model.lidar_bev import LidarBEVPlanner


class MotionBEVPlanner(LidarBEVPlanner):
    """lidar-bev with the velocity head and the detection-reading plan head: width 32, ``velocity``
    on with ``vel_weight`` 1, the plan head reading the top 16 detections (``agent_plan``)."""

    name = "motion-bev"
    defaults = {"width": 32, "velocity": True, "vel_weight": 1.0, "agent_plan": 16}
