# Fast preset: small images, for previews and the bundled demo.
base: default
sfm: {}
views: {}
depth:
  num_views: 4
  max_image_size: 640
fuse:
  min_views: 3
mesh:
  depth: 8
