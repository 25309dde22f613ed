# Default preset: balanced quality and time on a laptop CPU.
# Sections are stage names; each overrides that stage's defaults (see README "Configuration").
sfm:
  max_image_size: 1600          # working resolution of OUT/images (longest side)
  feature_max_image_size: 1600
  max_num_features: 8192
  matcher: auto                 # exhaustive up to 60 images, else sequential
  intrinsics: auto              # shared when all photos have one size
views:
  num_views: 5                  # reference + 4 sources for depth
  max_sources: 10               # ranked sources kept for fusion
depth: {}
fuse: {}
mesh: {}
