"""The shared base layer: what every package (``datagen``, ``nerf``, ``eval``, ``bench``) may import.

Imports run one way: ``nerfkit`` <- ``datagen`` <- ``nerf`` <- ``eval``. Nothing here imports
those packages. The public names are in ``__all__`` (importable from ``nerfkit`` itself or from
their module). Modules:

- :mod:`nerfkit.errors`   ``UserError`` and its kinds (one ``error:`` line, exit status 2)
- :mod:`nerfkit.config`   config dataclasses: fields, ``--flags``, JSON config files
- :mod:`nerfkit.cli`      the argparse parser class and the entry-point wrapper of every command
- :mod:`nerfkit.atomic`   atomic files and folders, removal of killed writers' temporaries
- :mod:`nerfkit.image`    compositing over a background, background colours, PSNR from MSE
- :mod:`nerfkit.png16`    the 16-bit PNG decoder (PIL reduces 16-bit colour PNGs to 8 bits)
- :mod:`nerfkit.mesh`     mesh file load and export
- :mod:`nerfkit.cameras`  look-at camera poses
- :mod:`nerfkit.meta`     JSON-safe values and package versions for result files
- :mod:`nerfkit.memory`   freed memory kept for reuse (glibc's malloc), set by every command
"""

from nerfkit.atomic import remove_orphans, replace_dir, write_bytes_atomic, write_text_atomic
from nerfkit.cameras import WORLD_UP, camera_radius, focal_from_fov, look_at_c2w
from nerfkit.cli import OneLineParser, run_main
from nerfkit.config import add_config_args, config_field, config_from_args, config_from_dict, load_config_file
from nerfkit.errors import DatasetError, MeshError, UserError
from nerfkit.image import BACKGROUND_RGB, PSNR_CAP_DB, background_rgb, composite, psnr_from_mse, to_rgba
from nerfkit.memory import reuse_freed_memory
from nerfkit.mesh import export_mesh, load_mesh
from nerfkit.meta import jsonable, versions
from nerfkit.png16 import PngError, read_png16

__all__ = [
    "BACKGROUND_RGB",
    "PSNR_CAP_DB",
    "WORLD_UP",
    "DatasetError",
    "MeshError",
    "OneLineParser",
    "PngError",
    "UserError",
    "add_config_args",
    "background_rgb",
    "camera_radius",
    "composite",
    "config_field",
    "config_from_args",
    "config_from_dict",
    "export_mesh",
    "focal_from_fov",
    "jsonable",
    "load_config_file",
    "load_mesh",
    "look_at_c2w",
    "psnr_from_mse",
    "read_png16",
    "remove_orphans",
    "replace_dir",
    "reuse_freed_memory",
    "run_main",
    "to_rgba",
    "versions",
    "write_bytes_atomic",
    "write_text_atomic",
]
