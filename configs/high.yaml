# High preset: full resolution, slower.
base: default
sfm: {}
views: {}
depth:
  num_views: 5
  max_image_size: 1600
fuse:
  min_views: 4
mesh:
  depth: 10
