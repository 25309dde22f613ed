# Default preset: balanced quality and time on a laptop CPU.
# Sections are stage names; each overrides that stage's defaults (docs/configuration.md).
sfm:
  max_image_size: 1600          # working resolution of OUT/images (longest side)
  feature_max_image_size: 1600
  max_num_features: 8192
  matcher: auto                 # exhaustive up to 30 images, else retrieval (video: sequential)
  intrinsics: auto              # shared when all photos have one size
views:
  max_sources: 10               # ranked sources kept for fusion
depth:
  num_views: 5          # reference + 4 ranked sources (paper)
  max_image_size: 1152  # MVSTER's default test size
fuse:
  min_confidence: 0.5   # paper's DTU setting
  geometric: static     # 1 px / 1 % with >= min_views agreeing sources; 'dynamic' for large outdoor scenes
  min_views: 4
mesh:
  depth: 8
  trim_quantile: 0.05
  texture: true           # texture atlas cut from the photos: OUT/mesh/textured.obj/.mtl/.png, textured.glb
  texture_size: 2048
  texture_photos: 20
  texture_max_triangles: 150000
