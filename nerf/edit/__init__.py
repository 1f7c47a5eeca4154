"""Scene edits on the radiance field (DESIGN.md section 6), GUI-free and label-agnostic.

- ``targets``: for a deleted object, every training view's changed pixels, the edited depth
  (the surface behind it) and the edited colour (multi-view reprojection, then inpainting);
- ``reoptimise``: the masked re-optimisation of a field on a set of changed pixels with targets
  and a region to empty, anchored by a replay of the unchanged pixels (shared with the update
  from a new capture);
- ``delete``: the two together on a trained field and its RayDataset (``delete_from_field``);
- ``active``: which checkpoint a project shows now (the base model or the newest edit's).

This package imports only io and nerf: the labels come in as plain arrays and a lookup function
(the project-level apply, undo and redo live in editor.object_edits, which reads the labels and
the edit records).
"""
