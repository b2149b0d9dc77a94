"""The settings error of every ``datagen`` command's config, and the checks they share.

:class:`SettingError` names the config field at fault (the library's error); the command layer
(:mod:`datagen.cli`) turns it into the one-line error of the flag.
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "SettingError",
    "check_choice",
    "check_folder_name",
]


class SettingError(ValueError):
    """An invalid setting of a config (:class:`~datagen.scene_config.MakeSceneConfig`,
    :class:`~datagen.export.ExportConfig`), by config field name (the library's error).

    ``fields``: the field(s) at fault; ``problem``: what is wrong; ``product``: the problem is of
    the fields' product (``size`` x ``supersample``). ``str()`` is ``"<field>: <problem>"``
    (``"mesh, preset: ..."`` for two fields, the first field for a product), as a manifest line's
    error names it; the command layer (:mod:`datagen.cli`) names the flags instead.
    """

    def __init__(self, fields: str | tuple[str, ...], problem: str, product: bool = False):
        self.fields = (fields,) if isinstance(fields, str) else tuple(fields)
        self.problem = problem
        self.product = product
        super().__init__(f"{self.fields[0] if product else ', '.join(self.fields)}: {problem}")


def check_choice(name: str, value, choices) -> None:
    """A :class:`SettingError` on ``name`` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise SettingError(name, f"unknown value {value!r} (valid: {', '.join(choices)})")


def check_folder_name(name: str, value) -> None:
    """A :class:`SettingError` on ``name`` unless ``value`` names a folder (not empty, ``.`` or ``..``)."""
    if not str(value).strip() or not Path(value).name or Path(value).name in (".", ".."):
        raise SettingError(name, f"{value!r} is not a folder name")
