"""Posed synthetic datasets from meshes (``datagen``): the dataset format, scene generation, export.

Imports run one way: ``nerfkit`` <- ``datagen`` <- ``nerf`` <- ``eval``. The public API is the
modules in ``__all__``; those with many names list theirs in their own ``__all__``. They are
not imported here (``import datagen.dataset`` does not load OpenGL). Public modules:

- :mod:`datagen.dataset`        the dataset format: the one package that reads, writes and validates it
- :mod:`datagen.make_scene`     :func:`~datagen.make_scene.make_scene`: render one dataset (``datagen make-scene``)
- :mod:`datagen.scene_config`   :class:`~datagen.scene_config.MakeSceneConfig`, its flags and validation
- :mod:`datagen.make_scenes`    one dataset per manifest line as Ray tasks (``datagen make-scenes``)
- :mod:`datagen.export`         COLMAP, NeuS, nerfstudio writers (``datagen export``)
- :mod:`datagen.settings`       :class:`~datagen.settings.SettingError`: an invalid setting, by config field
- :mod:`datagen.output`         the atomic output folder of ``make-scene`` and ``export``
- :mod:`datagen.scene`          mesh files as parts (:func:`~datagen.scene.load_parts`), normalisation,
  the ground-truth ``mesh.ply`` (:func:`~datagen.scene.export_parts`)
- :mod:`datagen.scene_file`     ``--scene FILE``: several objects placed in one frame
- :mod:`datagen.presets`        the built-in scenes
- :mod:`datagen.cameras`        camera directions, splits, paths and pose noise
- :mod:`datagen.render`         the OpenGL renderer (:class:`~datagen.render.MeshRenderer`)
- :mod:`datagen.cli`            the ``datagen`` command line

Internal modules of ``make-scene`` (one per role): :mod:`datagen.geometry` (the world-frame
scene), :mod:`datagen.camera_plan`, :mod:`datagen.render_splits`, :mod:`datagen.scene_json`,
:mod:`datagen._gl`.
"""

__all__ = [
    "cameras",
    "cli",
    "dataset",
    "export",
    "make_scene",
    "make_scenes",
    "output",
    "presets",
    "render",
    "scene",
    "scene_config",
    "scene_file",
    "settings",
]
