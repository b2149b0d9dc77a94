"""``nerf``: train a coarse/fine NeRF on a posed dataset and render it.

Sub-packages by role: ``nerf.render`` (rays, samplers, compositing, whole images), ``nerf.fields``
(the radiance fields, the occupancy grid, the model), ``nerf.train`` (config, the loop, losses,
checkpoints, torchrun); the commands at the top: ``nerf.cli`` (``nerf train|render|view``),
``nerf.render_run`` (``nerf render``), ``nerf.view`` (``nerf view``).
"""

__all__ = ["fields", "render", "train"]
