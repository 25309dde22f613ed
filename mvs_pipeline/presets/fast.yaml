# Fast preset: small images, for previews and the bundled demo.
base: default
sfm:
  max_image_size: 800
  feature_max_image_size: 800
  max_num_features: 4096
depth:
  num_views: 4
  max_image_size: 640
fuse:
  min_views: 3
mesh:
  depth: 8
  texture: true
  texture_size: 1024
  texture_photos: 12
  texture_max_triangles: 100000
