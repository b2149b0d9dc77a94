"""The shared base layer: what every package (``datagen``, ``nerf``, ``eval``, ``bench``) may import.

Imports run one way: ``nerfkit`` <- ``datagen`` <- ``nerf`` <- ``eval``. Nothing here imports
those packages. Modules:

- :mod:`nerfkit.errors`   ``UserError`` and its kinds (one ``error:`` line, exit status 2)
- :mod:`nerfkit.config`   config dataclasses: fields, ``--flags``, JSON config files
- :mod:`nerfkit.cli`      the argparse parser class and the entry-point wrapper of every command
- :mod:`nerfkit.atomic`   atomic files and folders, removal of killed writers' temporaries
- :mod:`nerfkit.image`    compositing over a background, background colours, PSNR from MSE
- :mod:`nerfkit.png16`    the 16-bit PNG decoder (PIL reduces 16-bit colour PNGs to 8 bits)
- :mod:`nerfkit.mesh`     mesh file load and export
- :mod:`nerfkit.cameras`  look-at camera poses
- :mod:`nerfkit.meta`     JSON-safe values and package versions for result files
"""
