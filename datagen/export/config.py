"""The settings of ``datagen export``: :class:`ExportConfig`, its validation and the splits it names."""

from __future__ import annotations

from dataclasses import dataclass

from datagen.dataset import SPLITS
from datagen.settings import SettingError, check_choice, check_folder_name
from nerfkit.config import config_field

FORMATS = ("colmap", "neus", "nerfstudio")
BACKGROUND_CHOICES = ("auto", "white", "black")
DEPTH_CHOICES = ("auto", "yes", "no")


@dataclass
class ExportConfig:
    """Settings of ``datagen export``; every field is also a ``--flag``."""

    data: str = config_field("", "dataset folder (ours, NeRF-synthetic, or instant-ngp/nerfstudio transforms.json)")
    format: str = config_field("colmap", "output format: colmap | neus | nerfstudio")
    out: str = config_field("out/export", "output folder (written beside it, renamed into place when complete)")
    splits: str = config_field("train,val,test", "comma-separated splits to export (splits.json says which is which)")
    mesh: str = config_field("", "ground-truth mesh in the dataset's world frame; empty: the dataset's mesh_path")
    points: int = config_field(100000, "surface samples of the mesh (colmap points3D.txt, nerfstudio sparse_pc.ply)")
    seed: int = config_field(0, "seed of the surface samples")
    background: str = config_field(
        "auto", "colour the RGB images are composited on: auto (scene.json's; white where none) | white | black"
    )
    masks: bool = config_field(True, "write masks (alpha > --mask-threshold as 255, else 0); neus always does")
    mask_threshold: float = config_field(0.5, "alpha above which a mask pixel is foreground")
    depth: str = config_field(
        "auto",
        "16-bit depth PNGs (colmap depths/, nerfstudio depth_file_path): auto (where the dataset has depth) | "
        "yes (an error without) | no",
    )
    sphere_padding: float = config_field(1.1, "neus: scale_mat's radius over the mesh's bounding sphere (aabb's)")
    overwrite: bool = config_field(False, "replace an existing --out (only once the export is complete)")


def parse_splits(text: str) -> tuple[str, ...]:
    """``"train,test"`` -> ``("train", "test")``; unknown or no splits are a ``SettingError``."""
    items = [s.strip() for s in str(text).split(",") if s.strip()]
    bad = [s for s in items if s not in SPLITS]
    if bad or not items:
        raise SettingError("splits", f"{bad[0] if bad else text!r}: expected some of {', '.join(SPLITS)}")
    return tuple(s for s in SPLITS if s in items)


def validate(cfg: ExportConfig) -> None:
    """A :class:`~datagen.settings.SettingError` naming the config field for any invalid setting
    (``datagen export`` names the flag)."""
    check_choice("format", cfg.format, FORMATS)
    check_choice("background", cfg.background, BACKGROUND_CHOICES)
    check_choice("depth", cfg.depth, DEPTH_CHOICES)
    if not str(cfg.data).strip():
        raise SettingError("data", "required (the dataset folder to export)")
    if isinstance(cfg.points, bool) or cfg.points < 0:
        raise SettingError("points", f"must be >= 0, got {cfg.points}")
    if not 0 <= cfg.mask_threshold < 1:
        raise SettingError("mask_threshold", f"must be in [0, 1), got {cfg.mask_threshold}")
    if not cfg.sphere_padding >= 1:
        raise SettingError("sphere_padding", f"must be >= 1, got {cfg.sphere_padding}")
    parse_splits(cfg.splits)
    check_folder_name("out", cfg.out)
