"""Visualisation over the curation library: altair charts (:mod:`curation.viz.charts`), the viser
clip viewer (:mod:`curation.viz.scene3d`) and notebook helpers (:mod:`curation.viz.notebook`).
The core never imports this package."""
