"""cloudstudio: phone video of a room -> radiance field -> labelled, editable, exportable scene.

Importing the package is cheap on purpose: it holds the version only, so `cloudstudio --help`
starts instantly. Heavy libraries (torch, open3d, pycolmap, pyrender) are imported inside the
module that needs them.
"""

__version__ = "0.1.0"
