"""activead's library: pools, selection, the active-learning loop, metrics and manifests.

The core never imports ``model`` (planners plug in through :class:`curation.planner.Planner`)
nor ``curation.viz``.
"""

__version__ = "0.1.0"
