# High preset: full resolution, slower.
base: default
sfm:
  max_image_size: 2400
  feature_max_image_size: 2400
  max_num_features: 16384
  extraction: {sift.estimate_affine_shape: true, sift.domain_size_pooling: true}  # slower, more robust
views:
  max_sources: 10
depth:
  num_views: 5
  max_image_size: 1600
fuse:
  min_views: 4
mesh:
  depth: 10
  texture: true
  texture_size: 4096
  texture_photos: 24
  texture_max_triangles: 200000    # <= the report viewer's 200k, so it shows the texture
