"""Rendering: rays -> samples -> fields -> composited colour.

Plain functions on tensors: ``rays`` (camera rays, box intersection), ``march`` (packed ragged
samples), ``sampling`` (stratified and importance samples), ``volrend`` (weights, compositing,
losses). ``options``: :class:`RenderOptions` and :class:`RenderResult`; the two samplers
``sparse`` and ``dense``; ``image``: :func:`render_rays`, whole images and supersampling.
"""

from nerf.render.image import edge_pixels, render_image, render_rays
from nerf.render.options import RenderOptions, RenderResult, points_at, test_options

__all__ = ["RenderOptions", "RenderResult", "edge_pixels", "points_at", "render_image", "render_rays", "test_options"]
