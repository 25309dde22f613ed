"""The one place that owns file formats: atomic writes, MVSNet cams/pairs/PFM, COLMAP models,
view selections, depth maps and PLY. Stages ask this package; they never build formats themselves."""
