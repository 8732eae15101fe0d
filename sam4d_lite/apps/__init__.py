"""Interactive tools in the browser: a click-to-prompt annotator and a scene viewer.

    sam4d-lite annotate DIR     viser app: click in the LiDAR or the camera image, propagate,
                                correct, export labels in the sequence folder format
    sam4d-lite scene DIR        meshcat: the street, the ego trajectory, boxes and one LiDAR frame

Both bind to 127.0.0.1 by default and print the address to open. The annotator's logic is a plain
class, ``Annotator`` (no browser needed: tests and notebooks drive it directly); ``AnnotatorApp``
is the viser GUI around it. ``SceneViewer`` is the meshcat side.
"""

from __future__ import annotations

from pathlib import Path


def check_sequence_dir(path, name: str = "sequence_dir") -> Path:
    """``path`` as a ``Path`` if it is a sequence folder; a ``ValueError`` naming ``name`` if not."""
    from data_synth.io import load_meta

    p = Path(path)
    if not p.exists():
        raise ValueError(f"{name}: {str(p)!r} does not exist")
    if not p.is_dir():
        raise ValueError(f"{name}: {str(p)!r} is not a folder")
    try:
        load_meta(p)
    except ValueError as e:
        raise ValueError(f"{name}: {e}") from None
    return p


from .annotator import Annotator, AnnotatorApp, serve_annotator
from .scene_viewer import SceneViewer, serve_scene

__all__ = ["Annotator", "AnnotatorApp", "SceneViewer", "check_sequence_dir", "serve_annotator", "serve_scene"]
