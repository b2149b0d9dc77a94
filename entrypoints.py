"""The console scripts' entry points: the one module above every package.

``nerf eval ...`` runs the ``eval`` command line; every other ``nerf ...`` runs ``nerf.cli``.
The dispatch lives here, not in ``nerf``, so that imports keep running one way
(``nerfkit`` <- ``datagen`` <- ``nerf`` <- ``eval``): ``nerf`` never imports ``eval``.
"""

from __future__ import annotations

import sys


def nerf_main(argv: list[str] | None = None) -> int:
    """The ``nerf`` command: ``nerf eval ...`` goes to :func:`eval.cli.main`, the rest to
    :func:`nerf.cli.main`; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["eval"]:
        from eval.cli import main as eval_main

        return eval_main(argv[1:])
    from nerf.cli import main as nerf_cli_main

    return nerf_cli_main(argv)


if __name__ == "__main__":
    sys.exit(nerf_main())
