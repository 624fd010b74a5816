"""Data layer: multi-domain image folders, the generated built-in dataset, reproducible splits."""

from .builtin import (
    BUILTIN_CLASSES,
    BUILTIN_DOMAINS,
    BUILTIN_VERSION,
    builtin_root,
    contact_sheet,
    generate_builtin,
    render_image,
)
from .folder import IMAGE_EXTENSIONS, DatasetError, ImageLoadWarning, MultiDomainImageFolder, load_rgb
from .splits import split_indices, stratified_split

__all__ = [
    "BUILTIN_CLASSES",
    "BUILTIN_DOMAINS",
    "BUILTIN_VERSION",
    "IMAGE_EXTENSIONS",
    "DatasetError",
    "ImageLoadWarning",
    "MultiDomainImageFolder",
    "builtin_root",
    "contact_sheet",
    "generate_builtin",
    "load_rgb",
    "render_image",
    "split_indices",
    "stratified_split",
]
